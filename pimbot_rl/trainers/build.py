"""Build what a :class:`~pimbot_rl.trainers.Trainer` trains with, from a :class:`TrainConfig`.

:func:`build_learner` makes the game core, the policy (one set of parameters per seed), the
adversary's manipulations and the receivers' defences, and the learner of the config (its other
networks, loss and optimisers: :mod:`pimbot_rl.learners`); :func:`build_callbacks` makes the loggers, progress bar and video
the config asks for. Invalid arguments become a :class:`ConfigError` naming the field.

The numeric hyperparameters of :data:`ROW_ALGORITHM_FIELDS` may differ from row to row (the
jobs of a packed sweep, :mod:`pimbot_rl.trainers.packed`): :func:`row_hyperparameters` turns
the rows' configs into what the learner takes, a float wherever the rows agree (exactly what a
run alone uses) and a per-row tensor where they differ (:mod:`pimbot_rl.modules.rows`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import torch

from pimbot_rl.config.schema import AlgorithmConfig, ConfigError, TrainConfig
from pimbot_rl.envs import GameCore
from pimbot_rl.envs.registry import make_core
from pimbot_rl.learners import Learner, LearnerParts, learner_class
from pimbot_rl.modules import rows as R
from pimbot_rl.modules.lio import PolicyNet
from pimbot_rl.trainers import limits
from pimbot_rl.trainers.callbacks import Callback, EvalVideoCallback, LoggerCallback, ProgressBar
from pimbot_rl.transforms import AgentTransform
from pimbot_rl.transforms.registry import build_transforms

#: the algorithm fields that may take one value per row: the learner takes each as a float, or
#: as a ``[rows]`` tensor where the rows differ (learning rates, coefficients, ``r_max``); the ε
#: schedule is evaluated per row (:meth:`~pimbot_rl.trainers.Trainer.epsilon`)
ROW_ALGORITHM_FIELDS = (
    "lr_actor",
    "lr_incentive",
    "lr_cost",
    "cost_coeff",
    "entropy_coeff",
    "r_max",
    "epsilon_start",
    "epsilon_end",
    "epsilon_div",
)
#: those the learner takes as values (the ε schedule's fields are read by the trainer)
_ROW_VALUES = ("lr_actor", "lr_incentive", "lr_cost", "cost_coeff", "entropy_coeff", "r_max", "epsilon_start")


def row_hyperparameters(
    algorithms: Sequence[AlgorithmConfig], device: torch.device | str | None = None
) -> dict[str, Any]:
    """The per-row hyperparameters of rows whose configs are ``algorithms`` (one per row).

    Each of the learner's fields becomes :func:`~pimbot_rl.modules.rows.per_row` of the rows'
    values: a float when they agree, else a ``float64`` ``[rows]`` tensor on ``device``.

    Examples:
        >>> a, b = AlgorithmConfig(), AlgorithmConfig(lr_actor=1e-3)
        >>> h = row_hyperparameters([a, a, b])
        >>> h["lr_incentive"], h["lr_actor"].tolist()
        (0.001, [0.0001, 0.0001, 0.001])
    """
    return {name: R.per_row([getattr(a, name) for a in algorithms], device=device) for name in _ROW_VALUES}


def build_core(cfg: TrainConfig) -> GameCore:
    """The game core of ``cfg.env``; a kind or option the registry refuses raises ``ConfigError``."""
    e = cfg.env
    try:
        return make_core(e.kind, **e.registry_kwargs())
    except (TypeError, ValueError) as err:  # e.g. an unknown key in env.options
        raise ConfigError(f"env ({e.kind}): {err}") from None


def build_run_transforms(
    cfg: TrainConfig, core: GameCore
) -> tuple[list[AgentTransform], list[AgentTransform]]:
    """``(act, learn)`` transforms of ``cfg``'s manipulation and defence, for its seeds."""
    try:
        return build_transforms(
            cfg.manipulation,
            cfg.defence,
            n_agents=core.n_agents,
            adversary=cfg.adversary,
            stay_action=core.stay_action,
            r_max=cfg.algorithm.r_max,
            n_actions=core.n_actions,
            seeds=cfg.seed_list,
        )
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err)) from None


def build_learner(
    cfg: TrainConfig,
    device: torch.device,
    *,
    seeds: Sequence[int] | None = None,
    transforms: tuple[list[AgentTransform], list[AgentTransform]] | None = None,
    hparams: dict[str, Any] | None = None,
) -> Learner:
    """The :class:`~pimbot_rl.learners.Learner` of ``cfg.algorithm.name``, for its seeds, on ``device``.

    The trainer builds what every learner has: the game core, the run's manipulations and
    defences, and the policy (one set of parameters per seed); the learner (:data:`~pimbot_rl.
    learners.LEARNERS`) builds the rest. Seed ``s`` initialises its policy, then the learner's
    other networks, from one generator seeded with ``s``, so a seed's initial weights do not
    depend on the other seeds. ``seeds`` / ``transforms`` (act, learn) replace the config's (a
    packed trainer's rows and its groups' transforms, :mod:`pimbot_rl.trainers.packed`), and
    ``hparams`` (of :func:`row_hyperparameters`, one value per row) the config's values.
    """
    a = cfg.algorithm
    try:
        cls = learner_class(a.name)
    except ValueError as err:
        raise ConfigError(f"algorithm.name: {err}") from None
    seeds = cfg.seed_list if seeds is None else [int(s) for s in seeds]
    h = row_hyperparameters([a], device) if hparams is None else hparams
    core = build_core(cfg)
    # a run that cannot fit refuses before its networks allocate (and the machine swaps)
    held = limits.learner_bytes(
        len(seeds),
        core.n_agents,
        core.obs_dim,
        core.n_actions,
        a.policy_hidden,
        a.incentive_hidden,
        a.name == "lio",
    )
    limits.check_memory(held, limits.run_size(dataclasses.replace(cfg, seeds=seeds)))
    gens = [torch.Generator().manual_seed(int(s) & 0x7FFFFFFFFFFFFFFF) for s in seeds]
    policy = PolicyNet(
        core.obs_dim,
        core.n_actions,
        core.n_agents,
        a.policy_hidden,
        (len(seeds),),
        epsilon=h["epsilon_start"],
        generators=gens,
    ).to(device)
    act_transforms, learn_transforms = build_run_transforms(cfg, core) if transforms is None else transforms
    return cls.build(LearnerParts(cfg, core, policy, act_transforms, learn_transforms, h, gens, device))


def build_callbacks(cfg: TrainConfig, extra: Sequence[Callback] = ()) -> list[Callback]:
    """The callbacks ``cfg`` asks for, with ``extra``, in the order they run.

    The loggers come first (they log an evaluation before ``extra`` sees it, and close after
    every ``on_train_end``), then ``extra``, the evaluation video and the progress bar.
    """
    callbacks: list[Callback] = [LoggerCallback(cfg.logger)] if cfg.logger else []
    callbacks += list(extra)
    if cfg.eval_video:
        callbacks.append(EvalVideoCallback())
    if cfg.progress:
        callbacks.append(ProgressBar())
    return callbacks
