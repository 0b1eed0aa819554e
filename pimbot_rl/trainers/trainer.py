"""The LIO / PG training loop with vectorised seeds, evaluation, logging and checkpoints.

One iteration (docs/SCIENCE.md §3.2, steps 1–5) for all ``S`` seeds at once::

    τ  = rollout(θ, η)                   # act-time manipulations applied while acting
    la = LIOLoss.lookahead(τ)            # θ̂ (graph to η) + the θ̂ each agent actually reaches
    τ̂  = rollout(θ̂, η)
    losses = LIOLoss(pre=τ, post=τ̂)      # incentive loss through θ̂, cost of giving on τ
    η ← Adam(loss_incentive), η ← Adam(loss_cost)   (two optimisers, as the reference)
    θ ← θ̂

Seeds are a batch dimension of everything (data, parameters, optimiser state — Adam is
element-wise), and every seed draws its randomness from its own counter-based stream, so a
seed's run is the same whether it trains alone or with 99 others.

Extension points are :class:`Callback` hooks; the loop itself stays small.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import yaml
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.envs.registry import make_core
from pimbot_rl.modules.lio import IncentiveNet, PolicyNet
from pimbot_rl.objectives.lio import LIOLoss
from pimbot_rl.objectives.pg import PGLoss
from pimbot_rl.objectives.updates import IncentiveUpdater
from pimbot_rl.trainers import io as rio
from pimbot_rl.trainers.config import ConfigError, TrainConfig
from pimbot_rl.trainers.metrics import episode_metrics
from pimbot_rl.trainers.rng import SeedStreams
from pimbot_rl.trainers.rollout import rollout
from pimbot_rl.utils import flatten

log = logging.getLogger("pimbot_rl")

EVAL_SALT = 0x2545F491  # evaluation streams are disjoint from the training streams


class NonFiniteError(RuntimeError):
    """A loss, reward or incentive became NaN/inf; the message names the episode and seeds.

    The run stops at once: ``status.json`` says ``"failed"`` with this message as the reason,
    and the checkpoint on disk stays the last good one (a non-finite state is never saved).
    """


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped on SIGINT/SIGTERM (or a ``KeyboardInterrupt``); ``signum`` says which.

    It is a :class:`KeyboardInterrupt`, so ``except KeyboardInterrupt`` keeps working. When the
    stop came between iterations (a signal, the normal case) a final checkpoint was written
    and ``resume=true`` continues bit-identically; ``checkpoint_saved`` is ``False`` only when
    a ``KeyboardInterrupt`` was raised in the middle of an iteration, whose half-updated state
    is never saved (the previous checkpoint is kept).
    """

    def __init__(self, message: str, signum: int = signal.SIGINT, checkpoint_saved: bool = True) -> None:
        super().__init__(message)
        self.signum = int(signum)
        self.checkpoint_saved = checkpoint_saved


class RunDirExistsError(FileExistsError):
    """The run directory already holds a run and neither resume nor overwrite was asked."""


class Callback:
    """Hooks called by :class:`Trainer` (override the ones you need)."""

    def on_setup(self, trainer: Trainer) -> None: ...

    def on_iteration_end(self, trainer: Trainer, losses: dict[str, float] | None) -> None: ...

    def on_evaluation_end(
        self, trainer: Trainer, metrics: dict[str, torch.Tensor], rows: list[dict]
    ) -> None: ...

    def on_train_end(self, trainer: Trainer) -> None: ...


def metric_columns(game: str, n_agents: int, extras: Sequence[str] = ()) -> list[str]:
    """Column order of ``eval.csv`` for a game with ``n_agents`` agents.

    The ``received_<i>_<action>`` columns (see :mod:`pimbot_rl.trainers.metrics`) come last, so
    the columns before them are those of older runs, in the same order.

    Examples:
        >>> metric_columns("ipd", 2)[-4:]
        ['received_0_coop', 'received_0_defect', 'received_1_coop', 'received_1_defect']
    """
    from pimbot_rl.envs.games import game_of

    cols = ["episode", "seed", "collective_return", "success_rate", "steps", "epsilon"]
    per_agent = ["return", "total_return", "given", "received"]
    per_agent += list(game_of(game).per_agent_columns)
    per_agent += list(extras)
    for name in per_agent:
        cols += [f"{name}_{i}" for i in range(n_agents)]
    cols += [f"received_{i}_{a}" for i in range(n_agents) for a in game_of(game).action_names]
    return cols


def epsilon_at(episode: int, start: float, end: float, div: int) -> float:
    """Linear decay from ``start`` to ``end`` over ``div`` episodes, then constant."""
    if start <= end:
        return float(end)
    return float(max(end, start - (start - end) * episode / div))


class Trainer:
    """Trains ``n_seeds`` independent LIO (or PG) runs of one configuration in one process.

    Args:
        cfg: a :class:`~pimbot_rl.trainers.config.TrainConfig` (validated here).
        callbacks: extra :class:`Callback` objects.

    Examples:
        >>> from pimbot_rl.trainers import Trainer, TrainConfig
        >>> import tempfile
        >>> cfg = TrainConfig(n_seeds=2, episodes=20, eval_every=10, n_eval=2, progress=False,
        ...                   run_dir=tempfile.mkdtemp())
        >>> result = Trainer(cfg).train()
        >>> sorted(result)[:3], len(result["final"]["success_rate"])
        (['episode', 'final', 'run_dir'], 2)
    """

    def __init__(self, cfg: TrainConfig, callbacks: Sequence[Callback] = ()) -> None:
        self.cfg = cfg.validate()
        self.callbacks = list(callbacks)
        if cfg.eval_video:
            from pimbot_rl.trainers.callbacks import EvalVideoCallback

            self.callbacks.append(EvalVideoCallback())
        e, a = cfg.env, cfg.algorithm
        torch.set_num_threads(cfg.threads)
        self.device = torch.device(cfg.device)
        self.seeds = cfg.seed_list
        self.n_seeds = len(self.seeds)
        self.game = e.game
        try:
            self.core = make_core(e.kind, **e.registry_kwargs())
        except (TypeError, ValueError) as err:  # e.g. an unknown key in env.options
            raise ConfigError(f"env ({e.kind}): {err}") from None
        self.n_agents = self.core.n_agents
        gens = [torch.Generator().manual_seed(int(s) & 0x7FFFFFFFFFFFFFFF) for s in self.seeds]
        shape = (self.n_seeds,)
        self.policy = PolicyNet(
            self.core.obs_dim,
            self.core.n_actions,
            self.n_agents,
            a.policy_hidden,
            shape,
            epsilon=a.epsilon_start,
            generators=gens,
        ).to(self.device)
        self.is_lio = a.name == "lio"
        self.incentive: IncentiveNet | None = None
        from pimbot_rl.transforms.registry import build_transforms

        try:
            self.act_transforms, self.learn_transforms = build_transforms(
                cfg.manipulation,
                cfg.defence,
                n_agents=self.n_agents,
                adversary=cfg.adversary,
                stay_action=self.core.stay_action,
                r_max=a.r_max,
                n_actions=self.core.n_actions,
                seeds=self.seeds,
            )
        except (TypeError, ValueError) as err:
            raise ConfigError(str(err)) from None
        if self.is_lio:
            self.incentive = IncentiveNet(
                self.core.obs_dim,
                self.core.n_actions,
                self.n_agents,
                a.incentive_hidden,
                a.r_max,
                shape,
                generators=gens,
            ).to(self.device)
            self.loss = LIOLoss(
                self.policy,
                self.incentive,
                lookahead_lr=a.lr_actor,
                gamma=a.gamma,
                entropy_coeff=a.entropy_coeff,
                cost_coeff=a.cost_coeff,
                act_transforms=self.act_transforms,
                learn_transforms=self.learn_transforms,
                lookahead_models_adversary=a.lookahead_models_adversary,
                separate_givers=a.separate_givers,
                lookahead_mode=cfg.resolved_lookahead_mode,
                incentive_update=a.incentive_update,
                outer_epsilon=a.outer_epsilon,
                cost_units=a.cost_units,
            )
            self.loss.diagnostics = False
            self.updater: IncentiveUpdater | None = IncentiveUpdater(
                self.loss,
                lr_incentive=a.lr_incentive,
                lr_cost=a.lr_cost,
                adam_eps_style=a.adam_eps_style,
            )
        else:
            self.loss = PGLoss(
                self.policy,
                gamma=a.gamma,
                entropy_coeff=a.entropy_coeff,
                learn_transforms=self.learn_transforms,
            )
            self.updater = None
        self._transforms = [*self.act_transforms, *self.learn_transforms]
        # training rollouts may skip the incentive network when nothing reads what was sent:
        # observations that do not show incentives, no transform and no defence statistics
        # (the loss recomputes incentives from η anyway)
        self._skip_training_incentives = not self.core.observes_incentive and not self._transforms
        self.streams = SeedStreams(self.seeds, self.device)
        self.eval_streams = SeedStreams([s ^ EVAL_SALT for s in self.seeds], self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(self.seeds[0] & 0x7FFFFFFF)
        self.episode = 0
        self.last_eval: dict[str, float] = {}
        self.run_dir = Path(cfg.run_dir)
        self._stop_signal: int | None = None
        #: False from the start of an iteration until its evaluation row is written: a state
        #: caught in between (a KeyboardInterrupt raised mid-iteration) must never be saved
        self._consistent = True
        self._last_checkpoint_episode: int | None = None
        self._last_rollout: TensorDict | None = None
        self._final_metrics: dict[str, list[float]] = {}
        self._loggers: list[Any] = []
        extras = [n for n in ("energy", "distance") if n in _extra_names(self.core)]
        self.columns = metric_columns(self.game, self.n_agents, extras)
        # the metrics only need the robots' energy/distance among the core's extras
        self._record_extras = [k for k in self.core.extra_specs() if _key_name(k) in extras]

    # --------------------------------------------------------------- state
    def epsilon(self) -> float:
        a = self.cfg.algorithm
        return epsilon_at(self.episode, a.epsilon_start, a.epsilon_end, a.epsilon_div)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically."""
        return {
            "config": self.cfg.to_dict(),
            "episode": self.episode,
            "policy": [p.detach().clone() for p in self.policy.parameter_list()],
            "incentive": []
            if self.incentive is None
            else [p.detach().clone() for p in self.incentive.parameter_list()],
            **(
                {"opt_incentive": None, "opt_cost": None}
                if self.updater is None
                else self.updater.state_dict()
            ),
            "streams": self.streams.state_dict(),
            "eval_streams": self.eval_streams.state_dict(),
            "generator": self.generator.get_state(),
            "transforms": [t.state_dict() for t in (*self.act_transforms, *self.learn_transforms)],
            "last_eval": dict(self.last_eval),
        }

    def load_state_dict(self, state: dict[str, Any], source: str = "checkpoint") -> None:
        """Restore a :meth:`state_dict`; any mismatch or damage raises a ``CheckpointError``."""
        try:
            self._load_state_dict(state, source)
        except rio.CheckpointError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, RuntimeError, AttributeError) as err:
            what = f"missing entry {err}" if isinstance(err, KeyError) else f"{type(err).__name__}: {err}"
            raise rio.CheckpointError(
                f"{source} does not hold a usable state for this run ({what})"
            ) from None

    def _load_state_dict(self, state: dict[str, Any], source: str) -> None:
        if not isinstance(state, dict):
            raise rio.CheckpointError(f"{source}: expected a state dict, got {type(state).__name__}")
        saved = TrainConfig.from_dict(state["config"])
        if _learning_signature(saved) != _learning_signature(self.cfg):
            raise rio.CheckpointError(
                f"{source} was written by a different configuration; refusing to resume "
                "(only episodes, eval/checkpoint periods, loggers and progress may change)"
            )
        with torch.no_grad():
            for name, params in (
                ("policy", self.policy.parameter_list()),
                ("incentive", [] if self.incentive is None else self.incentive.parameter_list()),
            ):
                saved_params = state[name]
                if len(saved_params) != len(params) or any(
                    not isinstance(s, torch.Tensor) or s.shape != p.shape
                    for s, p in zip(saved_params, params)
                ):
                    raise rio.CheckpointError(f"{source}: {name} parameters do not match this model")
                if not all(bool(torch.isfinite(s).all()) for s in saved_params):
                    raise rio.CheckpointError(f"{source}: {name} parameters are not finite (NaN/inf)")
                for p, s in zip(params, saved_params):
                    p.copy_(s)
        if self.updater is not None:
            self.updater.load_state_dict(state)
        self.streams.load_state_dict(state["streams"])
        self.eval_streams.load_state_dict(state["eval_streams"])
        self.generator.set_state(state["generator"])
        transforms = (*self.act_transforms, *self.learn_transforms)
        if len(state["transforms"]) != len(transforms):
            raise rio.CheckpointError(f"{source}: transform states do not match this run")
        for t, s in zip(transforms, state["transforms"]):
            t.load_state_dict(s)
        self.episode = int(state["episode"])
        self._last_checkpoint_episode = self.episode
        self.last_eval = dict(state.get("last_eval", {}))

    def save_checkpoint(self) -> Path:
        """Write ``run_dir/checkpoint.pt`` atomically; a non-finite state is never written.

        Raises:
            NonFiniteError: if a parameter or optimiser state is NaN/inf (the file on disk
                then stays the last good checkpoint).
        """
        bad = self._nonfinite_state()
        if bad:
            raise NonFiniteError(
                f"non-finite {', '.join(bad)} at episode {self.episode} "
                f"{self._seed_report(self._nonfinite_seeds())}; not saving it: {self._kept()}"
            )
        path = self.run_dir / "checkpoint.pt"
        rio.save_checkpoint(path, self.state_dict())
        self._last_checkpoint_episode = self.episode
        return path

    # ------------------------------------------------------ finiteness checks
    def _tensors_by_seed(self) -> list[torch.Tensor]:
        """Parameters and Adam moments, each with the seed dim first."""
        out = [p.detach() for p in self.policy.parameter_list()]
        if self.incentive is not None:
            out += [p.detach() for p in self.incentive.parameter_list()]
        for _, opt in self._optimizers():
            for st in opt.state.values():
                out += [v for k, v in st.items() if k != "step" and isinstance(v, torch.Tensor)]
        return [t for t in out if t.dim() >= 1 and t.shape[0] == self.n_seeds]

    def _nonfinite_state(self) -> list[str]:
        bad = []
        if not all(bool(torch.isfinite(p).all()) for p in self.policy.parameter_list()):
            bad.append("policy parameters")
        if self.incentive is not None and not all(
            bool(torch.isfinite(p).all()) for p in self.incentive.parameter_list()
        ):
            bad.append("incentive parameters")
        for name, opt in self._optimizers():
            if not all(
                bool(torch.isfinite(v).all())
                for st in opt.state.values()
                for v in st.values()
                if isinstance(v, torch.Tensor)
            ):
                bad.append(f"{name} state")
        return bad

    def _optimizers(self) -> list[tuple[str, torch.optim.Optimizer]]:
        return [] if self.updater is None else self.updater.optimizers()

    def _nonfinite_seeds(self) -> list[int]:
        """The seeds whose parameters, optimiser state or last rollout hold a NaN/inf."""
        bad = torch.zeros(self.n_seeds, dtype=torch.bool)
        for t in self._tensors_by_seed():
            bad |= ~torch.isfinite(t).reshape(self.n_seeds, -1).all(-1).cpu()
        for key in (("next", *keys.REWARD), keys.INCENTIVE):
            v = None if self._last_rollout is None else self._last_rollout.get(key, None)
            if v is not None and v.is_floating_point():
                bad |= ~torch.isfinite(v).reshape(self.n_seeds, -1).all(-1).cpu()
        return [s for s, b in zip(self.seeds, bad.tolist()) if b]

    def _rollout_report(self) -> str:
        """Which recorded quantities of the last training rollout are non-finite, and where."""
        if self._last_rollout is None:
            return ""
        parts = []
        for name, key in (("rewards", ("next", *keys.REWARD)), ("incentives", keys.INCENTIVE)):
            v = self._last_rollout.get(key, None)
            if v is not None and v.is_floating_point():
                per_seed = ~torch.isfinite(v).reshape(self.n_seeds, -1).all(-1).cpu()
                seeds = [s for s, b in zip(self.seeds, per_seed.tolist()) if b]
                if seeds:
                    parts.append(f"{name} of seeds {seeds}")
        return f"; non-finite in the rollout: {', '.join(parts)}" if parts else ""

    def _seed_report(self, bad_seeds: list[int]) -> str:
        if bad_seeds:
            return f"for seeds {bad_seeds} (of {self.seeds})"
        return f"for some of seeds {self.seeds}"

    def _kept(self) -> str:
        if self._last_checkpoint_episode is None:
            return "no checkpoint was written yet"
        return f"the last good checkpoint (episode {self._last_checkpoint_episode}) is kept"

    # ---------------------------------------------------------- iterations
    def _rollout(
        self,
        batch: tuple[int, int],
        streams: SeedStreams,
        epsilon: float,
        params: list[torch.Tensor] | None = None,
        act_transforms=None,
        training: bool = False,
    ) -> TensorDict:
        return rollout(
            self.core,
            self.policy,
            self.incentive,
            batch,
            streams,
            epsilon=epsilon,
            act_transforms=self.act_transforms if act_transforms is None else act_transforms,
            generator=self.generator,
            device=self.device,
            policy_params=params,
            record_extras=self._record_extras,
            record_incentive=not (training and self._skip_training_incentives),
        )

    def iteration(self) -> dict[str, torch.Tensor]:
        """One LIO (or PG) iteration for every seed; returns the loss tensors."""
        eps = self.epsilon()
        self.policy.epsilon.fill_(eps)
        batch = (self.n_seeds, self.cfg.episodes_per_iter)
        for t in self._transforms:
            t.set_episode(self.episode)
        tau = self._rollout(batch, self.streams, eps, training=True)
        self._last_rollout = tau  # kept for the diagnosis of a non-finite loss
        for t in self.learn_transforms:
            t.update(tau)  # online statistics of the defences (what was actually sent)
        if not self.is_lio:
            theta = self.policy.parameter_list()
            out = self.loss(tau)
            grads = torch.autograd.grad(out["loss_actor"], theta)
            with torch.no_grad():
                for p, g in zip(theta, grads):
                    p.sub_(self.cfg.algorithm.lr_actor * g)
            return {"loss_actor": out["loss_actor"].detach()}
        la = self.loss.lookahead(tau, differentiable=self.updater.needs_differentiable_lookahead)
        tau_hat = self._rollout(batch, self.streams, eps, params=la.next_params, training=True)
        losses = self.updater.step(tau, tau_hat, la)
        self.loss.apply_update(la)
        return {"loss_actor": -la.objective.detach().sum(), **losses}

    @torch.no_grad()
    def evaluate(self) -> dict[str, torch.Tensor]:
        """Evaluate every seed on ``n_eval`` episodes with ε = 0 (the adversary keeps manipulating)."""
        td = self._rollout((self.n_seeds, self.cfg.n_eval), self.eval_streams, 0.0)
        metrics = episode_metrics(td, self.game)
        metrics["epsilon"] = torch.full((self.n_seeds,), self.epsilon())
        bad_cols = [k for k, v in metrics.items() if not bool(torch.isfinite(v).all())]
        if bad_cols:
            bad = torch.zeros(self.n_seeds, dtype=torch.bool)
            for k in bad_cols:
                bad |= ~torch.isfinite(metrics[k]).reshape(self.n_seeds).cpu()
            seeds = [s for s, b in zip(self.seeds, bad.tolist()) if b]
            raise NonFiniteError(
                f"non-finite evaluation metrics ({', '.join(bad_cols[:6])}"
                f"{', ...' if len(bad_cols) > 6 else ''}) at episode {self.episode} "
                f"{self._seed_report(seeds)}; {self._kept()}"
            )
        return metrics

    def _rows(self, metrics: dict[str, torch.Tensor]) -> list[dict[str, Any]]:
        cols = {k: v.tolist() for k, v in metrics.items()}
        rows = []
        for i, seed in enumerate(self.seeds):
            row = {"episode": self.episode, "seed": seed}
            row.update({k: float(v[i]) for k, v in cols.items()})
            rows.append(row)
        return rows

    # ---------------------------------------------------------------- loop
    def _setup_run_dir(self) -> rio.EvalCSV:
        ckpt = self.run_dir / "checkpoint.pt"
        # we hold the run's lock: temp files are leftovers of a killed writer
        if self.run_dir.is_dir():
            rio.remove_stale_temp_files(self.run_dir)
        existing = [p for p in ("eval.csv", "checkpoint.pt", "status.json") if (self.run_dir / p).exists()]
        if existing and not self.cfg.resume:
            if not self.cfg.overwrite:
                raise RunDirExistsError(
                    f"run_dir {self.run_dir} already holds a run ({', '.join(existing)}); pass "
                    "resume=true to continue it, overwrite=true to replace it, or another run_dir"
                )
            for p in existing:
                (self.run_dir / p).unlink()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        resume_episode = None
        if self.cfg.resume and ckpt.exists():
            self.load_state_dict(rio.load_checkpoint(ckpt), str(ckpt))
            resume_episode = self.episode
            log.info("resumed %s at episode %d", self.run_dir, self.episode)
        elif self.cfg.resume:
            self._check_fresh_start_allowed()
            log.info("resume requested but %s has no checkpoint: starting fresh", self.run_dir)
        rio.atomic_write_text(
            self.run_dir / "config.yaml", yaml.safe_dump(self.cfg.to_dict(), sort_keys=False)
        )
        rio.atomic_write_text(
            self.run_dir / "meta.json", json.dumps(rio.run_metadata(self.seeds), indent=2) + "\n"
        )
        return rio.EvalCSV(self.run_dir / "eval.csv", self.columns, resume_episode=resume_episode)

    def _check_fresh_start_allowed(self) -> None:
        """``resume=true`` without a checkpoint restarts from scratch, which rewrites eval.csv:
        allowed only if the rows there came from this very configuration (they are then
        recomputed identically), never over the results of another one."""
        saved_cfg = self.run_dir / "config.yaml"
        csv_path = self.run_dir / "eval.csv"
        if not saved_cfg.exists() or not csv_path.exists():
            return
        try:
            saved = TrainConfig.from_dict(yaml.safe_load(saved_cfg.read_text(encoding="utf-8")) or {})
            same = _learning_signature(saved) == _learning_signature(self.cfg)
        except (yaml.YAMLError, ValueError, TypeError, OSError):
            same = False
        if not same:
            raise RunDirExistsError(
                f"run_dir {self.run_dir} has no checkpoint to resume, and its eval.csv was written by "
                "a different configuration; pass overwrite=true to replace it, or another run_dir"
            )

    def _install_signal_handlers(self):
        """SIGINT and SIGTERM ask the loop to stop after the current iteration (a consistent
        state, checkpointed); a second SIGINT raises ``KeyboardInterrupt`` at once."""

        def handler(signum, frame):
            if self._stop_signal is not None and signum == signal.SIGINT:
                raise KeyboardInterrupt
            self._stop_signal = signum

        previous = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                previous[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread
                pass
        return previous

    def train(self) -> dict[str, Any]:
        """Run (or resume) training to ``cfg.episodes``; returns a summary dict.

        Crash safety: the run directory is locked for the duration (:class:`~pimbot_rl.
        trainers.io.RunLock`); checkpoints and ``status.json`` are replaced atomically and
        ``eval.csv`` rows appended whole, so a process killed at any moment (even by SIGKILL)
        loses at most the work since its last checkpoint and ``resume=true`` continues
        bit-identically. SIGINT/SIGTERM stop after the current iteration with a final
        checkpoint (``status.json``: ``"interrupted"``) and raise :class:`TrainingInterrupted`.
        A NaN/inf stops the run with :class:`NonFiniteError` (``"failed"``), keeping the last
        good checkpoint.
        """
        self._stop_signal = None
        try:
            lock = rio.RunLock(self.run_dir).acquire()
        except rio.RunLockedError as err:
            raise RunDirExistsError(str(err)) from None
        try:
            return self._train_locked()
        finally:
            lock.release()

    def _write_status(self, status: str, **fields: Any) -> None:
        rio.write_status(
            self.run_dir,
            status=status,
            episode=self.episode,
            episodes=self.cfg.episodes,
            seeds=self.seeds,
            **fields,
        )

    def _train_locked(self) -> dict[str, Any]:
        cfg = self.cfg
        csv_file = self._setup_run_dir()
        self._loggers = _make_loggers(cfg, self.run_dir)
        for cb in self.callbacks:
            cb.on_setup(self)
        # handlers first: whoever sees "running" can count on SIGINT/SIGTERM being handled
        previous = self._install_signal_handlers()
        bar = None
        t0, ep0 = time.perf_counter(), self.episode
        self._consistent = True
        saved = True
        try:
            try:
                self._write_status("running", pid=os.getpid())
                bar = _progress(cfg, self.episode)
                self._loop(csv_file, bar, t0, ep0)
            except KeyboardInterrupt:
                if self._stop_signal is None:
                    self._stop_signal = signal.SIGINT
            interrupted = self._stop_signal is not None and self.episode < cfg.episodes
            if self._consistent:
                self.save_checkpoint()
            else:
                saved = False
                log.warning(
                    "interrupted in the middle of an iteration: its state is not saved; %s", self._kept()
                )
        except Exception as err:
            reason = str(err) if isinstance(err, NonFiniteError) else f"{type(err).__name__}: {err}"
            self._write_status("failed", reason=reason, last_checkpoint_episode=self._last_checkpoint_episode)
            for lg in self._loggers:
                _close_logger(lg)
            raise
        finally:
            if bar is not None:
                bar.close()
            for sig, prev in previous.items():
                signal.signal(sig, prev)
        elapsed = time.perf_counter() - t0
        for cb in self.callbacks:
            cb.on_train_end(self)
        for lg in self._loggers:
            _close_logger(lg)
        status = "interrupted" if interrupted or not saved else "complete"
        self._write_status(
            status,
            wall_time_s=round(elapsed, 3),
            seed_episodes_per_s=round((self.episode - ep0) * self.n_seeds / max(elapsed, 1e-9), 1),
            last_checkpoint_episode=self._last_checkpoint_episode,
            **({"signal": signal.Signals(self._stop_signal).name} if status == "interrupted" else {}),
        )
        if status == "interrupted":
            name = signal.Signals(self._stop_signal).name
            where = (
                "checkpoint saved; resume=true continues it"
                if saved
                else f"mid-iteration state not saved; {self._kept()}"
            )
            raise TrainingInterrupted(
                f"training interrupted by {name} at episode {self.episode}; {where}",
                signum=self._stop_signal,
                checkpoint_saved=saved,
            )
        return {
            "run_dir": str(self.run_dir),
            "episode": self.episode,
            "final": self._final_metrics,
            "wall_time_s": elapsed,
        }

    def _loop(self, csv_file: rio.EvalCSV, bar, t0: float, ep0: int) -> None:
        cfg = self.cfg
        while self.episode < cfg.episodes:
            self._consistent = False
            losses = self.iteration()
            before = self.episode
            self.episode += cfg.episodes_per_iter
            self._check_losses(losses)
            for cb in self.callbacks:
                cb.on_iteration_end(self, losses)
            if self.episode // cfg.eval_every > before // cfg.eval_every or self.episode >= cfg.episodes:
                self._evaluate_and_log(csv_file)
            self._consistent = True
            if bar is not None:
                bar.update(self.episode - before)
                rate = (self.episode - ep0) * self.n_seeds / max(time.perf_counter() - t0, 1e-9)
                bar.set_postfix(
                    seed_eps=f"{rate:.0f}/s",
                    success=self.last_eval.get("success_rate", float("nan")),
                    R=self.last_eval.get("collective_return", float("nan")),
                    refresh=False,
                )
            if self.episode // cfg.checkpoint_every > before // cfg.checkpoint_every:
                self.save_checkpoint()
            if self._stop_signal is not None:
                break

    def _check_losses(self, losses: dict[str, torch.Tensor]) -> None:
        bad = _nonfinite_losses(losses)
        if bad:
            iteration = self.episode // self.cfg.episodes_per_iter
            raise NonFiniteError(
                f"non-finite {', '.join(bad)} at episode {self.episode} (iteration {iteration}) "
                f"{self._seed_report(self._nonfinite_seeds())}{self._rollout_report()}; "
                f"training stopped, {self._kept()}"
            )

    def _evaluate_and_log(self, csv_file: rio.EvalCSV) -> None:
        bad = self._nonfinite_state()
        if bad:  # NaN policies still sample (as action 0): never report such an evaluation
            raise NonFiniteError(
                f"non-finite {', '.join(bad)} at episode {self.episode} "
                f"{self._seed_report(self._nonfinite_seeds())}; training stopped, {self._kept()}"
            )
        metrics = self.evaluate()
        rows = self._rows(metrics)
        csv_file.append(rows)
        rio.write_status(
            self.run_dir, status="running", episode=self.episode, episodes=self.cfg.episodes, seeds=self.seeds
        )
        self._final_metrics = {k: v.tolist() for k, v in metrics.items()}
        self.last_eval = {k: float(v.float().mean()) for k, v in metrics.items()}
        for lg in self._loggers:
            try:
                lg.log_metrics({f"eval/{k}": v for k, v in self.last_eval.items()}, step=self.episode)
            except Exception as err:  # a broken logger must never stop training
                log.warning("logger %s failed (%s); disabling it", type(lg).__name__, err)
                self._loggers.remove(lg)
        for cb in self.callbacks:
            cb.on_evaluation_end(self, metrics, rows)


def _nonfinite_losses(losses: dict[str, torch.Tensor]) -> list[str]:
    """Names of the losses that are NaN/inf (one fused check in the common all-finite case)."""
    stacked = torch.stack([v.reshape(()) for v in losses.values()])
    if bool(torch.isfinite(stacked).all()):
        return []
    return [k for k, v in losses.items() if not bool(torch.isfinite(v).all())]


def _check_finite(losses: dict[str, torch.Tensor], episode: int, seeds: Sequence[int]) -> None:
    bad = _nonfinite_losses(losses)
    if bad:
        raise NonFiniteError(
            f"non-finite {', '.join(bad)} at episode {episode} (seeds {list(seeds)}); the last good "
            "checkpoint is kept"
        )


def _learning_signature(cfg: TrainConfig) -> dict[str, Any]:
    d = cfg.to_dict()
    for k in (
        "episodes",
        "eval_every",
        "checkpoint_every",
        "logger",
        "progress",
        "resume",
        "overwrite",
        "run_dir",
        "threads",
        "eval_video",
    ):
        d.pop(k, None)
    d["seeds"] = cfg.seed_list
    d.pop("seed", None)
    d.pop("n_seeds", None)
    return d


def _key_name(key) -> str:
    return key[-1] if isinstance(key, tuple) else key


def _extra_names(core) -> list[str]:
    return [_key_name(k) for k in core.extra_specs()]


def _progress(cfg: TrainConfig, start: int):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(
        total=cfg.episodes,
        initial=start,
        unit="ep",
        dynamic_ncols=True,
        desc=f"{cfg.env.name}/{cfg.algorithm.name}/{cfg.manipulation.get('name', 'none')}",
        disable=None,  # only on a terminal: a log file gets the summary lines, not thousands of \r updates
        mininterval=0.5,
    )


def _make_loggers(cfg: TrainConfig, run_dir: Path) -> list[Any]:
    loggers: list[Any] = []
    name = f"{cfg.env.name}__{cfg.algorithm.name}__{cfg.manipulation.get('name', 'none')}"
    for kind in cfg.logger:
        try:
            if kind == "csv":
                from torchrl.record.loggers import CSVLogger

                loggers.append(CSVLogger(exp_name=name, log_dir=str(run_dir / "logs")))
            elif kind == "wandb":
                os.environ.setdefault("WANDB_MODE", "offline")
                os.environ.setdefault("WANDB_SILENT", "true")
                from torchrl.record.loggers import WandbLogger

                loggers.append(
                    WandbLogger(
                        exp_name=name,
                        save_dir=str(run_dir),
                        project="pimbot_rl",
                        mode="offline",
                        config=cfg.to_dict(),
                        log_env_packages=False,
                    )
                )
        except Exception as err:  # wandb missing or broken: keep training, eval.csv is written anyway
            log.warning("could not start the %s logger (%s); continuing without it", kind, err)
    for lg in loggers:
        try:
            lg.log_hparams(flatten(cfg.to_dict()))
        except Exception:  # hparams are a nicety
            pass
    return loggers


def _close_logger(lg) -> None:
    exp = getattr(lg, "experiment", None)
    finish = getattr(exp, "finish", None)
    if callable(finish):
        try:
            finish()
        except Exception:  # pragma: no cover
            pass
