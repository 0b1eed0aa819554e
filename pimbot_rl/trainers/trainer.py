"""The LIO / PG training loop with vectorised seeds, evaluation, logging and checkpoints.

One iteration (SPEC §3, steps 1–5) for all ``S`` seeds at once::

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
import math
import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import yaml
from tensordict import TensorDict

from pimbot_rl.envs.registry import make_core
from pimbot_rl.modules.lio import IncentiveNet, PolicyNet
from pimbot_rl.objectives.lio import LIOLoss
from pimbot_rl.objectives.pg import PGLoss
from pimbot_rl.trainers import io as rio
from pimbot_rl.trainers.config import TrainConfig
from pimbot_rl.trainers.metrics import episode_metrics
from pimbot_rl.trainers.rng import SeedStreams
from pimbot_rl.trainers.rollout import rollout

log = logging.getLogger("pimbot_rl")

EVAL_SALT = 0x2545F491  # evaluation streams are disjoint from the training streams


class NonFiniteError(RuntimeError):
    """A loss, reward or incentive became NaN/inf; the message names the episode and seeds."""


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
    """Column order of ``eval.csv`` for a game with ``n_agents`` agents."""
    cols = ["episode", "seed", "collective_return", "success_rate", "steps", "epsilon"]
    per_agent = ["return", "total_return", "given", "received"]
    per_agent += ["coop"] if game == "ipd" else ["lever", "door"]
    per_agent += list(extras)
    for name in per_agent:
        cols += [f"{name}_{i}" for i in range(n_agents)]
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
        >>> cfg = TrainConfig(n_seeds=2, episodes=20, eval_every=10, n_eval=2, progress=False,
        ...                   run_dir="/tmp/pimbot_doc_run")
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
        self.core = make_core(
            e.kind,
            n_agents=e.n_agents,
            min_at_lever=e.min_at_lever,
            max_steps=e.max_steps,
            randomize=e.randomize,
            options=e.options,
        )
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

        self.act_transforms, self.learn_transforms = build_transforms(
            cfg.manipulation,
            cfg.defence,
            n_agents=self.n_agents,
            adversary=cfg.adversary,
            stay_action=self.core.stay_action,
            r_max=a.r_max,
            n_actions=self.core.n_actions,
            seed=self.seeds[0],
        )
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
            )
            self.loss.diagnostics = False
            eta = self.incentive.parameter_list()
            self.opt_incentive = torch.optim.Adam(eta, lr=a.lr_incentive, fused=True)
            self.opt_cost = torch.optim.Adam(eta, lr=a.lr_cost, fused=True) if a.cost_coeff > 0 else None
        else:
            self.loss = PGLoss(
                self.policy,
                gamma=a.gamma,
                entropy_coeff=a.entropy_coeff,
                learn_transforms=self.learn_transforms,
            )
            self.opt_incentive = self.opt_cost = None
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
            "opt_incentive": None if self.opt_incentive is None else self.opt_incentive.state_dict(),
            "opt_cost": None if self.opt_cost is None else self.opt_cost.state_dict(),
            "streams": self.streams.state_dict(),
            "eval_streams": self.eval_streams.state_dict(),
            "generator": self.generator.get_state(),
            "transforms": [t.state_dict() for t in (*self.act_transforms, *self.learn_transforms)],
            "last_eval": dict(self.last_eval),
        }

    def load_state_dict(self, state: dict[str, Any], source: str = "checkpoint") -> None:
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
                    s.shape != p.shape for s, p in zip(saved_params, params)
                ):
                    raise rio.CheckpointError(f"{source}: {name} parameters do not match this model")
                for p, s in zip(params, saved_params):
                    p.copy_(s)
        if self.opt_incentive is not None:
            self.opt_incentive.load_state_dict(state["opt_incentive"])
        if self.opt_cost is not None:
            self.opt_cost.load_state_dict(state["opt_cost"])
        self.streams.load_state_dict(state["streams"])
        self.eval_streams.load_state_dict(state["eval_streams"])
        self.generator.set_state(state["generator"])
        for t, s in zip((*self.act_transforms, *self.learn_transforms), state["transforms"]):
            t.load_state_dict(s)
        self.episode = int(state["episode"])
        self.last_eval = dict(state.get("last_eval", {}))

    def save_checkpoint(self) -> Path:
        path = self.run_dir / "checkpoint.pt"
        rio.save_checkpoint(path, self.state_dict())
        return path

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
        la = self.loss.lookahead(tau)
        tau_hat = self._rollout(batch, self.streams, eps, params=la.next_params, training=True)
        out = self.loss(TensorDict(pre=tau, post=tau_hat, batch_size=[]), lookahead=la)
        eta = self.incentive.parameter_list()
        g_inc = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=self.opt_cost is not None)
        g_cost = torch.autograd.grad(out["loss_cost"], eta) if self.opt_cost is not None else None
        for p, g in zip(eta, g_inc):
            p.grad = g
        self.opt_incentive.step()
        if g_cost is not None:
            for p, g in zip(eta, g_cost):
                p.grad = g
            self.opt_cost.step()
        for p in eta:
            p.grad = None
        self.loss.apply_update(la)
        return {k: out[k].detach() for k in ("loss_actor", "loss_incentive", "loss_cost")}

    @torch.no_grad()
    def evaluate(self) -> dict[str, torch.Tensor]:
        """Evaluate every seed on ``n_eval`` episodes with ε = 0 (the adversary keeps manipulating)."""
        td = self._rollout((self.n_seeds, self.cfg.n_eval), self.eval_streams, 0.0)
        metrics = episode_metrics(td, self.game)
        metrics["epsilon"] = torch.full((self.n_seeds,), self.epsilon())
        for name in ("collective_return",):
            if not torch.isfinite(metrics[name]).all():
                bad = [self.seeds[i] for i in (~torch.isfinite(metrics[name])).nonzero().flatten().tolist()]
                raise NonFiniteError(f"non-finite {name} at episode {self.episode} for seeds {bad}")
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
            log.info("resume requested but %s has no checkpoint: starting fresh", self.run_dir)
        rio.atomic_write_text(
            self.run_dir / "config.yaml", yaml.safe_dump(self.cfg.to_dict(), sort_keys=False)
        )
        rio.atomic_write_text(
            self.run_dir / "meta.json", json.dumps(rio.run_metadata(self.seeds), indent=2) + "\n"
        )
        return rio.EvalCSV(self.run_dir / "eval.csv", self.columns, resume_episode=resume_episode)

    def _install_signal_handlers(self):
        def handler(signum, frame):
            self._stop_signal = signum

        previous = {}
        for sig in (signal.SIGTERM,):
            try:
                previous[sig] = signal.signal(sig, handler)
            except ValueError:  # not the main thread
                pass
        return previous

    def train(self) -> dict[str, Any]:
        """Run (or resume) training to ``cfg.episodes``; returns a summary dict."""
        cfg = self.cfg
        csv_file = self._setup_run_dir()
        self._loggers = _make_loggers(cfg, self.run_dir)
        for cb in self.callbacks:
            cb.on_setup(self)
        rio.write_status(
            self.run_dir,
            status="running",
            episode=self.episode,
            episodes=cfg.episodes,
            seeds=self.seeds,
            pid=os.getpid(),
        )
        previous = self._install_signal_handlers()
        bar = _progress(cfg, self.episode)
        t0, ep0 = time.perf_counter(), self.episode
        status = "complete"
        try:
            while self.episode < cfg.episodes:
                losses = self.iteration()
                before = self.episode
                self.episode += cfg.episodes_per_iter
                _check_finite(losses, self.episode, self.seeds)
                for cb in self.callbacks:
                    cb.on_iteration_end(self, losses)
                if self.episode // cfg.eval_every > before // cfg.eval_every or self.episode >= cfg.episodes:
                    self._evaluate_and_log(csv_file)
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
                    status = "interrupted"
                    break
        except KeyboardInterrupt:
            status = "interrupted"
        except NonFiniteError as err:
            rio.write_status(
                self.run_dir,
                status="failed",
                reason=str(err),
                episode=self.episode,
                episodes=cfg.episodes,
                seeds=self.seeds,
            )
            raise
        finally:
            if bar is not None:
                bar.close()
            for sig, prev in previous.items():
                signal.signal(sig, prev)
        elapsed = time.perf_counter() - t0
        self.save_checkpoint()
        for cb in self.callbacks:
            cb.on_train_end(self)
        for lg in self._loggers:
            _close_logger(lg)
        rio.write_status(
            self.run_dir,
            status=status,
            episode=self.episode,
            episodes=cfg.episodes,
            seeds=self.seeds,
            wall_time_s=round(elapsed, 3),
            seed_episodes_per_s=round((self.episode - ep0) * self.n_seeds / max(elapsed, 1e-9), 1),
        )
        if status == "interrupted":
            raise KeyboardInterrupt(f"training interrupted at episode {self.episode}; checkpoint saved")
        return {
            "run_dir": str(self.run_dir),
            "episode": self.episode,
            "final": self._final_metrics,
            "wall_time_s": elapsed,
        }

    def _evaluate_and_log(self, csv_file: rio.EvalCSV) -> None:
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


def _check_finite(losses: dict[str, torch.Tensor], episode: int, seeds: Sequence[int]) -> None:
    stacked = torch.stack([v.reshape(()) for v in losses.values()])
    if not bool(torch.isfinite(stacked).all()):
        bad = [k for k, v in losses.items() if not bool(torch.isfinite(v).all())]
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
            lg.log_hparams(_flatten(cfg.to_dict()))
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


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        elif isinstance(v, (list, tuple)):
            out[key] = str(list(v))
        elif v is None or (isinstance(v, float) and math.isnan(v)):
            out[key] = "null"
        else:
            out[key] = v
    return out
