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

import logging
import os
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from pimbot_rl.config.schema import AlgorithmConfig, TrainConfig
from pimbot_rl.modules import rows as R
from pimbot_rl.trainers import checkpoint as checkpoint_api
from pimbot_rl.trainers import faults, limits, nonfinite
from pimbot_rl.trainers import io as rio
from pimbot_rl.trainers.build import build_callbacks, build_learner, row_hyperparameters
from pimbot_rl.trainers.callbacks import Callback

# the errors are raised here and were defined here: this stays a place to import them from
from pimbot_rl.trainers.errors import NonFiniteError, RunDirExistsError, TrainingInterrupted
from pimbot_rl.trainers.metrics import episode_metrics, metric_columns, reported_extras
from pimbot_rl.trainers.rng import SeedStreams
from pimbot_rl.trainers.rollout import rollout
from pimbot_rl.trainers.run_dir import locked, open_run, settle_pending_checkpoints
from pimbot_rl.trainers.signals import StopSignals

__all__ = [
    "Callback",
    "NonFiniteError",
    "RunDirExistsError",
    "Trainer",
    "TrainingInterrupted",
    "epsilon_at",
    "metric_columns",
]

log = logging.getLogger("pimbot_rl")

EVAL_SALT = 0x2545F491  # evaluation streams are disjoint from the training streams


def epsilon_at(episode: int, start: float, end: float, div: int) -> float:
    """Linear decay from ``start`` to ``end`` over ``div`` episodes, then constant."""
    if start <= end:
        return float(end)
    return float(max(end, start - (start - end) * episode / div))


class Trainer:
    """Trains ``n_seeds`` independent runs of one configuration (and learner) in one process.

    Args:
        cfg: a :class:`~pimbot_rl.config.schema.TrainConfig` (validated here).
        callbacks: extra :class:`Callback` objects (the config's loggers, video and progress
            bar are added by :func:`~pimbot_rl.trainers.build.build_callbacks`).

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
        self._build(cfg.validate(), cfg.seed_list, None, callbacks)

    def _build(
        self,
        cfg: TrainConfig,
        seeds: Sequence[int],
        transforms: tuple[list, list] | None,
        callbacks: Sequence[Callback],
        algorithms: Sequence[AlgorithmConfig] | None = None,
    ) -> None:
        """Build the learner of ``cfg`` for the rows ``seeds``.

        ``transforms`` (act, learn) replace the config's, for a packed trainer's groups, and
        ``algorithms`` (one per row) its numeric hyperparameters
        (:data:`~pimbot_rl.trainers.build.ROW_ALGORITHM_FIELDS`; default: ``cfg.algorithm``'s).
        """
        self.cfg = cfg
        limits.check_threads(cfg.threads)
        torch.set_num_threads(cfg.threads)
        self.device = torch.device(cfg.device)
        self.seeds = list(seeds)
        self.n_seeds = len(self.seeds)
        self.game = cfg.env.game
        algorithms = [cfg.algorithm] * self.n_seeds if algorithms is None else list(algorithms)
        if len(algorithms) != self.n_seeds:
            raise ValueError(f"expected one algorithm config per row ({self.n_seeds}), got {len(algorithms)}")
        #: every row's hyperparameters: floats where the rows agree, per-row tensors where not
        self.hparams = row_hyperparameters(algorithms, self.device)
        #: every row's ε schedule (start, end, div)
        self._epsilon_schedules = [(a.epsilon_start, a.epsilon_end, a.epsilon_div) for a in algorithms]
        #: the learner plug-in (:mod:`pimbot_rl.learners`): networks, loss, optimisers, its iteration
        self.learner = build_learner(
            cfg, self.device, seeds=self.seeds, transforms=transforms, hparams=self.hparams
        )
        self.core = self.learner.core
        self.act_transforms, self.learn_transforms = (
            self.learner.act_transforms,
            self.learner.learn_transforms,
        )
        self.n_agents = self.core.n_agents
        #: every transform, act-time then learn-time (the order of their checkpointed states)
        self.transforms = [*self.act_transforms, *self.learn_transforms]
        self.callbacks = build_callbacks(cfg, callbacks)
        # training rollouts may skip the incentive network when nothing reads what was sent:
        # observations that do not show incentives, no transform and no defence statistics
        # (the loss recomputes incentives from η anyway)
        self._skip_training_incentives = not self.core.observes_incentive and not self.transforms
        self.streams = SeedStreams(self.seeds, self.device)
        self.eval_streams = SeedStreams([s ^ EVAL_SALT for s in self.seeds], self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(self.seeds[0] & 0x7FFFFFFF)
        self.episode = 0
        self.last_eval: dict[str, float] = {}
        self.run_dir = Path(cfg.run_dir)
        self.last_checkpoint_episode: int | None = None
        #: the run's eval.csv, once the run directory is open (its record goes into checkpoints)
        self.eval_csv: rio.EvalCSV | None = None
        #: the last training rollout, kept for the diagnosis of a non-finite loss
        self.last_rollout: TensorDict | None = None
        #: False from the start of an iteration until its evaluation row is written: a state
        #: caught in between (a KeyboardInterrupt raised mid-iteration) must never be saved
        self._consistent = True
        self._stop = StopSignals()
        self._final_metrics: dict[str, list[float]] = {}
        extras, self._record_extras = reported_extras(self.core)
        self.columns = metric_columns(self.game, self.n_agents, extras)

    # --------------------------------------------------------------- state
    @property
    def policy(self):
        """The learner's policy (every learner acts with one; one set of parameters per seed)."""
        return self.learner.policy

    @property
    def incentive(self):
        """The learner's incentive network, ``None`` for a learner that gives no incentives."""
        return self.learner.incentive

    @property
    def loss(self):
        """The learner's loss module."""
        return self.learner.loss

    @property
    def updater(self):
        """The learner's incentive optimisers (LIO), else ``None``."""
        return getattr(self.learner, "updater", None)

    def epsilon(self) -> float | torch.Tensor:
        """The exploration ε at the current episode (the config's linear decay, :func:`epsilon_at`).

        A float; in a packed trainer whose jobs' schedules give their rows different values
        at this episode, a ``float64`` tensor of one ε per row (:func:`~pimbot_rl.modules.rows.per_row`).
        """
        at = {s: epsilon_at(self.episode, *s) for s in set(self._epsilon_schedules)}
        return R.per_row([at[s] for s in self._epsilon_schedules], device=self.device)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue bit-identically (:func:`~pimbot_rl.trainers.checkpoint.trainer_state`)."""
        return checkpoint_api.trainer_state(self)

    def load_state_dict(self, state: dict[str, Any], source: str = "checkpoint") -> None:
        """Restore a :meth:`state_dict` to resume; any mismatch or damage raises a ``CheckpointError``."""
        checkpoint_api.restore(self, state, source)

    def load_weights(
        self,
        checkpoint: str | os.PathLike | dict[str, Any],
        *,
        source: str | None = None,
        transforms: bool = True,
    ) -> TrainConfig:
        """Load a checkpoint's weights (and transforms' state) to evaluate them; returns its config.

        ``checkpoint``: a file, a run directory or a loaded state (``source`` names it in
        errors). It must come from the same game, agents, networks and seeds; the env itself
        may differ (a transfer). See :func:`~pimbot_rl.trainers.checkpoint.restore_weights`.

        Examples:
            >>> import tempfile
            >>> from pimbot_rl.trainers import TrainConfig, Trainer
            >>> cfg = TrainConfig(n_seeds=2, episodes=4, eval_every=4, n_eval=1, progress=False,
            ...                   logger=[], run_dir=tempfile.mkdtemp())
            >>> _ = Trainer(cfg).train()
            >>> fresh = Trainer(cfg)
            >>> fresh.load_weights(cfg.run_dir).env.name, fresh.episode
            ('er_2_1', 4)
        """
        return checkpoint_api.restore_weights(self, checkpoint, source=source, transforms=transforms)

    def save_checkpoint(self) -> Path:
        """Write ``run_dir/checkpoint.pt`` atomically; a non-finite state is never written.

        Raises:
            NonFiniteError: if a parameter or optimiser state is NaN/inf (the file on disk
                then stays the last good checkpoint).
        """
        nonfinite.check_state(self, then="not saving it: ")
        path = self.run_dir / "checkpoint.pt"
        rio.save_checkpoint(path, self.state_dict())
        self.last_checkpoint_episode = self.episode
        faults.point("checkpoint_saved")
        return path

    # ---------------------------------------------------------- iterations
    def _rollout(
        self,
        batch: tuple[int, int],
        streams: SeedStreams,
        epsilon: float | torch.Tensor,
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
        """One iteration of the learner for every seed; returns the loss tensors.

        The loop collects τ with the learner's networks and hands it to
        :meth:`~pimbot_rl.learners.Learner.update`, with a way to collect more (LIO's τ̂ with θ̂).
        """
        eps = self.epsilon()
        self.policy.set_epsilon(eps)
        batch = (self.n_seeds, self.cfg.episodes_per_iter)
        for t in self.transforms:
            t.set_episode(self.episode)
        tau = self._rollout(batch, self.streams, eps, training=True)
        self.last_rollout = tau
        for t in self.learn_transforms:
            t.update(tau)  # online statistics of the defences (what was actually sent)

        def collect(params):
            return self._rollout(batch, self.streams, eps, params=params, training=True)

        return self.learner.update(tau, collect)

    @torch.no_grad()
    def evaluate(self) -> dict[str, torch.Tensor]:
        """Evaluate every seed on ``n_eval`` episodes with ε = 0 (the adversary keeps manipulating)."""
        td = self._rollout((self.n_seeds, self.cfg.n_eval), self.eval_streams, 0.0)
        metrics = episode_metrics(td, self.game)
        eps = self.epsilon()
        metrics["epsilon"] = (
            eps.to(device="cpu", dtype=torch.float32) if R.is_rows(eps) else torch.full((self.n_seeds,), eps)
        )
        nonfinite.check_metrics(self, metrics)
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
    def train(self) -> dict[str, Any]:
        """Run (or resume) training to ``cfg.episodes``; returns a summary dict.

        Crash safety: the run directory is locked for the duration (:class:`~pimbot_rl.
        trainers.io.RunLock`); checkpoints and ``status.json`` are replaced atomically and
        ``eval.csv`` rows appended whole, so a process killed at any moment (even by SIGKILL)
        loses at most the work since its last checkpoint and ``resume=true`` continues
        bit-identically. SIGINT/SIGTERM stop after the current iteration with a final
        checkpoint (``status.json``: ``"interrupted"``) and raise :class:`TrainingInterrupted`.
        A NaN/inf stops the run with :class:`NonFiniteError` (``"failed"``), keeping the last
        good checkpoint. What the run directory may already hold: :mod:`~pimbot_rl.trainers.run_dir`.
        """
        self._stop = StopSignals()
        with locked(self.run_dir):
            return self._train_locked()

    def _resume_from(self, state: dict[str, Any], source: str) -> int:
        self.load_state_dict(state, source)
        return self.episode

    def _fire(self, hook: str, *args: Any) -> None:
        """Call ``hook`` on every callback that has it, in order."""
        for cb in self.callbacks:
            method = getattr(cb, hook, None)
            if method is not None:
                method(self, *args)

    def _write_status(self, status: str, **fields: Any) -> None:
        """``status.json``: the status, the episode, the last checkpoint and the record of ``eval.csv``."""
        fields.setdefault("last_checkpoint_episode", self.last_checkpoint_episode)
        if self.eval_csv is not None:
            fields.setdefault("eval_csv", self.eval_csv.record.to_dict())
        rio.write_status(
            self.run_dir,
            status=status,
            episode=self.episode,
            episodes=self.cfg.episodes,
            seeds=self.seeds,
            **fields,
        )

    def _open(self) -> None:
        """Make the run directory ready (new, resumed or replaced) and open its ``eval.csv``."""
        settled = settle_pending_checkpoints([self.run_dir])  # a pack's checkpoint, interrupted
        if settled:
            log.info("%s: %s", self.run_dir, settled)
        self.eval_csv = open_run(self.run_dir, self.cfg, self.columns, self._resume_from)

    def _train_locked(self) -> dict[str, Any]:
        cfg, stop = self.cfg, self._stop
        self._open()
        self._fire("on_setup")
        # handlers first: whoever sees "running" can count on SIGINT/SIGTERM being handled
        stop.install()
        t0, ep0 = time.perf_counter(), self.episode
        self._consistent = True
        saved = True
        try:
            try:
                self._write_status("running", pid=os.getpid())
                if cfg.init_from is not None and self.last_checkpoint_episode is None:  # fresh, not resumed
                    checkpoint_api.init_weights(self, cfg.init_from)
                self._loop()
            except KeyboardInterrupt:
                if stop.signum is None:
                    stop.signum = signal.SIGINT
            interrupted = stop.signum is not None and self.episode < cfg.episodes
            if self._consistent:
                self.save_checkpoint()
            else:
                saved = False
                log.warning(
                    "interrupted in the middle of an iteration: its state is not saved; %s",
                    nonfinite.kept_checkpoint(self),
                )
        except Exception as err:
            reason = str(err) if isinstance(err, NonFiniteError) else f"{type(err).__name__}: {err}"
            self._write_status("failed", reason=reason)
            self._fire("on_close")
            raise
        finally:
            stop.restore()
        elapsed = time.perf_counter() - t0
        self._fire("on_train_end")
        self._fire("on_close")
        status = "interrupted" if interrupted or not saved else "complete"
        self._write_status(
            status,
            wall_time_s=round(elapsed, 3),
            seed_episodes_per_s=round((self.episode - ep0) * self.n_seeds / max(elapsed, 1e-9), 1),
            **({"signal": signal.Signals(stop.signum).name} if status == "interrupted" else {}),
        )
        if status == "interrupted":
            name = signal.Signals(stop.signum).name
            where = (
                "checkpoint saved; resume=true continues it"
                if saved
                else f"mid-iteration state not saved; {nonfinite.kept_checkpoint(self)}"
            )
            raise TrainingInterrupted(
                f"training interrupted by {name} at episode {self.episode}; {where}",
                signum=stop.signum,
                checkpoint_saved=saved,
            )
        return {
            "run_dir": str(self.run_dir),
            "episode": self.episode,
            "final": self._final_metrics,
            "wall_time_s": elapsed,
        }

    def _loop(self) -> None:
        cfg = self.cfg
        first = True
        while self.episode < cfg.episodes:
            self._consistent = False
            drawn = self.streams.counter
            losses = self.iteration()
            if first:  # the draws of one iteration tell whether the streams last the run
                first = False
                limits.check_stream_budget(
                    self.streams.counter,
                    self.streams.counter - drawn,
                    limits.iterations_left(
                        self.episode + cfg.episodes_per_iter, cfg.episodes, cfg.episodes_per_iter
                    ),
                    "iteration",
                )
            before = self.episode
            self.episode += cfg.episodes_per_iter
            nonfinite.check_losses(self, losses)
            self._fire("on_iteration_end", losses)
            if self.episode // cfg.eval_every > before // cfg.eval_every or self.episode >= cfg.episodes:
                self._evaluate_and_log()
            self._consistent = True
            if self.episode // cfg.checkpoint_every > before // cfg.checkpoint_every:
                self.save_checkpoint()
                self._write_status("running")  # its last_checkpoint_episode, for the launchers
            if self._stop.signum is not None:
                break

    def _check_eval_budget(self, drawn: int) -> None:
        """After an evaluation: whether the evaluation streams last the rest of the run."""
        cfg = self.cfg
        evals_left = (cfg.episodes - self.episode) // cfg.eval_every + 1
        limits.check_stream_budget(
            self.eval_streams.counter, self.eval_streams.counter - drawn, evals_left, "evaluation"
        )

    def _evaluate_and_log(self) -> None:
        # NaN policies still sample (as action 0): never report such an evaluation
        nonfinite.check_state(self, then="training stopped, ")
        drawn = self.eval_streams.counter
        metrics = self.evaluate()
        self._check_eval_budget(drawn)
        rows = self._rows(metrics)
        self.eval_csv.append(rows)
        faults.point("eval_appended")
        self._write_status("running")
        self._final_metrics = {k: v.tolist() for k, v in metrics.items()}
        self.last_eval = {k: float(v.float().mean()) for k, v in metrics.items()}
        self._fire("on_evaluation_end", metrics, rows)
