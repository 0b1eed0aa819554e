"""Hooks of the training loop, and the ready-made callbacks: loggers, progress bar, video.

A :class:`Callback` sees the :class:`~pimbot_rl.trainers.Trainer` at fixed points of a run;
everything that watches a run without changing it (TorchRL loggers, the progress bar, the
evaluation video) is one, so the loop itself holds only the algorithm and its bookkeeping.
:func:`~pimbot_rl.trainers.build.build_callbacks` makes those a config asks for.
"""

from __future__ import annotations

import copy
import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase

from pimbot_rl import keys
from pimbot_rl.transforms.act import ActPipeline
from pimbot_rl.utils import flatten

if TYPE_CHECKING:
    from pimbot_rl.trainers.trainer import Trainer

log = logging.getLogger("pimbot_rl")


class Callback:
    """Hooks called by :class:`~pimbot_rl.trainers.Trainer` (override the ones you need).

    In order: :meth:`on_setup` once the run directory is ready; after every iteration
    :meth:`on_iteration_end`, then :meth:`on_evaluation_end` if it evaluated;
    :meth:`on_train_end` when training stopped normally (done or interrupted); and
    :meth:`on_close` last, whatever happened (also after a failure): release there what
    :meth:`on_setup` opened. Callbacks run in the order of ``Trainer.callbacks``.
    """

    def on_setup(self, trainer: Trainer) -> None:
        """Once, when the run directory is ready and before the first iteration."""

    def on_iteration_end(self, trainer: Trainer, losses: dict[str, float] | None) -> None:
        """After every iteration, with the losses it returned."""

    def on_evaluation_end(self, trainer: Trainer, metrics: dict[str, torch.Tensor], rows: list[dict]) -> None:
        """After an evaluation, with its per-seed ``metrics`` and the ``eval.csv`` ``rows`` it wrote."""

    def on_train_end(self, trainer: Trainer) -> None:
        """When training stopped normally (done or interrupted), not after a failure."""

    def on_close(self, trainer: Trainer) -> None:
        """Last, whatever happened: release what :meth:`on_setup` opened."""


def run_name(trainer: Trainer) -> str:
    """``ENV__ALGO__MANIPULATION``, the name of a run in its loggers."""
    cfg = trainer.cfg
    return f"{cfg.env.name}__{cfg.algorithm.name}__{cfg.manipulation.get('name', 'none')}"


class LoggerCallback(Callback):
    """The TorchRL loggers of ``cfg.logger`` (``csv`` under ``run_dir/logs``, ``wandb`` offline).

    They get the flattened config as hyperparameters and every evaluation's seed means as
    ``eval/<column>``. A logger never stops training: one that cannot start, or fails later,
    is dropped with a warning (``eval.csv`` is written anyway).
    """

    def __init__(self, kinds: list[str]) -> None:
        self.kinds = list(kinds)
        self.loggers: list[Any] = []

    def on_setup(self, trainer: Trainer) -> None:
        """Start every logger of :attr:`kinds` and give it the flattened config."""
        cfg, run_dir = trainer.cfg, trainer.run_dir
        name = run_name(trainer)
        self.loggers = []
        for kind in self.kinds:
            try:
                if kind == "csv":
                    from torchrl.record.loggers import CSVLogger

                    self.loggers.append(CSVLogger(exp_name=name, log_dir=str(run_dir / "logs")))
                elif kind == "wandb":
                    os.environ.setdefault("WANDB_MODE", "offline")
                    os.environ.setdefault("WANDB_SILENT", "true")
                    from torchrl.record.loggers import WandbLogger

                    self.loggers.append(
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
        for lg in self.loggers:
            try:
                lg.log_hparams(flatten(cfg.to_dict()))
            except Exception:  # hparams are a nicety
                pass

    def on_evaluation_end(self, trainer: Trainer, metrics, rows) -> None:
        """Log the evaluation's seed means as ``eval/<column>`` at the current episode."""
        for lg in self.loggers:
            try:
                lg.log_metrics({f"eval/{k}": v for k, v in trainer.last_eval.items()}, step=trainer.episode)
            except Exception as err:  # a broken logger must never stop training
                log.warning("logger %s failed (%s); disabling it", type(lg).__name__, err)
                self.loggers.remove(lg)

    def on_close(self, trainer: Trainer) -> None:
        """Finish the loggers that have a run to finish (wandb)."""
        for lg in self.loggers:
            finish = getattr(getattr(lg, "experiment", None), "finish", None)
            if callable(finish):
                try:
                    finish()
                except Exception:  # pragma: no cover
                    pass


class ProgressBar(Callback):
    """A tqdm bar of the episodes, with the seed-episodes per second and the last evaluation.

    It shows only on a terminal: a log file gets the summary lines, not thousands of updates.
    """

    def __init__(self) -> None:
        self.bar = None

    def on_setup(self, trainer: Trainer) -> None:
        """Open the bar at the run's current episode."""
        from tqdm import tqdm

        cfg = trainer.cfg
        self._t0, self._ep0, self._shown = time.perf_counter(), trainer.episode, trainer.episode
        self.bar = tqdm(
            total=cfg.episodes,
            initial=trainer.episode,
            unit="ep",
            dynamic_ncols=True,
            desc=f"{cfg.env.name}/{cfg.algorithm.name}/{cfg.manipulation.get('name', 'none')}",
            disable=None,  # only on a terminal
            mininterval=0.5,
        )

    def on_iteration_end(self, trainer: Trainer, losses) -> None:
        """Advance the bar to the current episode."""
        self.bar.update(trainer.episode - self._shown)
        self._shown = trainer.episode
        self._postfix(trainer)

    def on_evaluation_end(self, trainer: Trainer, metrics, rows) -> None:
        """Show the new evaluation's success rate and collective return."""
        self._postfix(trainer)

    def _postfix(self, trainer: Trainer) -> None:
        rate = (trainer.episode - self._ep0) * trainer.n_seeds / max(time.perf_counter() - self._t0, 1e-9)
        self.bar.set_postfix(
            seed_eps=f"{rate:.0f}/s",
            success=trainer.last_eval.get("success_rate", float("nan")),
            R=trainer.last_eval.get("collective_return", float("nan")),
            refresh=False,
        )

    def on_close(self, trainer: Trainer) -> None:
        """Close the bar."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def seed_policy(trainer: Trainer, seed_index: int = 0, generator: torch.Generator | None = None):
    """A TorchRL-style policy (td -> td) acting with one seed's policy (ε = 0) and incentives.

    It works on unbatched envs (``batch_size=()``) such as the one a video is recorded from.
    """
    gen = generator or torch.Generator().manual_seed(trainer.seeds[seed_index] & 0x7FFFFFFF)
    pol = trainer.policy
    params = [p.detach()[seed_index : seed_index + 1] for p in pol.parameter_list()]
    probs_fn = pol.prepared(params, 0.0)
    give = None
    if trainer.incentive is not None:
        inc_params = [p.detach()[seed_index : seed_index + 1] for p in trainer.incentive.parameter_list()]
        give = trainer.incentive.prepared(inc_params)

    # this seed's own copy of the manipulations (a stochastic one gets this seed's stream only)
    transforms = copy.deepcopy(trainer.act_transforms)
    for t in transforms:
        t.set_seeds([trainer.seeds[seed_index]])
    act = ActPipeline(transforms)

    def sample(obs: torch.Tensor) -> torch.Tensor:
        return torch.multinomial(probs_fn(obs)[0], 1, generator=gen).squeeze(-1).unsqueeze(0)

    @torch.no_grad()
    def policy(td: TensorDictBase) -> TensorDictBase:
        # the act step shared with the trainer's rollouts: the incentives are computed on the
        # executed joint action (after a bypass), then the gift manipulations apply
        obs = td.get(keys.OBSERVATION).unsqueeze(0)  # [1, N, D]: one "seed"
        step = act(obs, sample, give)
        td.set(keys.ACTION, step.action[0])
        td.set(keys.INCENTIVE, step.incentive[0])
        return td

    return policy


class EvalVideoCallback(Callback):
    """At the end of training, film one evaluation episode of a robot room (seed 0).

    The GIF goes to ``run_dir/eval_episode.gif`` and, with the wandb logger, to the wandb run
    (offline) as a video.
    """

    def __init__(self, seed_index: int = 0) -> None:
        self.seed_index = seed_index
        self.path: Path | None = None

    def on_train_end(self, trainer: Trainer) -> None:
        """Film the episode (robot rooms only; others are skipped with a log line) and log it to wandb."""
        if trainer.cfg.env.kind != "bullet_escape_room":
            log.info("eval_video: only robot rooms can be filmed; skipping for %s", trainer.cfg.env.kind)
            return
        from pimbot_rl.envs.bullet_room import record_episode
        from pimbot_rl.envs.registry import make_env

        e = trainer.cfg.env
        env = make_env(e.kind, **e.registry_kwargs())
        try:
            self.path = record_episode(
                env, seed_policy(trainer, self.seed_index), trainer.run_dir / "eval_episode.gif"
            )
        finally:
            env.close()
        loggers = [lg for cb in trainer.callbacks if isinstance(cb, LoggerCallback) for lg in cb.loggers]
        for lg in loggers:
            if type(lg).__name__ == "WandbLogger":
                try:
                    import wandb

                    # a GIF file goes to wandb as is (no video encoder needed, works offline)
                    lg.experiment.log(
                        {"eval/episode": wandb.Video(str(self.path), format="gif")}, step=trainer.episode
                    )
                except Exception as err:  # a failed upload must not fail the run
                    log.warning("could not log the evaluation video to wandb: %s", err)
