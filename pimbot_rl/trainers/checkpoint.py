"""What a checkpoint holds, and the two ways to restore it into a :class:`~pimbot_rl.trainers.Trainer`.

* :func:`restore` (``resume=true``) takes the whole state: weights, optimiser moments, random
  streams, transforms and episode, so the run continues bit-identically. The checkpoint must
  come from the same learning problem (:meth:`TrainConfig.learning_signature
  <pimbot_rl.config.schema.TrainConfig.learning_signature>`).
* :func:`restore_weights` (``pimbot-rl evaluate``) takes what a policy *is*: the weights, the
  transforms' state and the episode, into a trainer that may play another env of the same
  game (a transfer to the robot room), with other evaluation settings.
* :func:`init_weights` (``init_from=``) starts a fresh run from another run's weights: those of
  :func:`restore_weights`, with the episode count back at 0 (fine-tuning on robots).

Both check every parameter's shape and finiteness, and turn any damage into a
:class:`~pimbot_rl.trainers.io.CheckpointError` that names the source and the problem. Files
are read with :func:`~pimbot_rl.trainers.io.load_checkpoint`, which never executes anything.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pimbot_rl.config.schema import TrainConfig
from pimbot_rl.trainers import io as rio

if TYPE_CHECKING:
    from pimbot_rl.trainers.trainer import Trainer

#: what a checkpoint's weights and transform states depend on, besides the parameter shapes
#: (checked one by one): a value for each, read from a config
WEIGHT_FIELDS: dict[str, Callable[[TrainConfig], Any]] = {
    "env.game": lambda c: c.env.game,
    "env.n_agents": lambda c: c.env.n_agents,
    "algorithm.name": lambda c: c.algorithm.name,
    "algorithm.policy_hidden": lambda c: list(c.algorithm.policy_hidden),
    "algorithm.incentive_hidden": lambda c: list(c.algorithm.incentive_hidden),
    "seeds": lambda c: c.seed_list,
}
#: ... and what the transforms' states depend on
TRANSFORM_FIELDS: dict[str, Callable[[TrainConfig], Any]] = {
    "manipulation": lambda c: c.manipulation,
    "defence": lambda c: c.defence,
    "adversary": lambda c: c.adversary,
}


def trainer_state(trainer: Trainer) -> dict[str, Any]:
    """Everything needed to continue bit-identically."""
    return {
        "config": trainer.cfg.to_dict(),
        "episode": trainer.episode,
        **trainer.learner.state_dict(),
        "streams": trainer.streams.state_dict(),
        "eval_streams": trainer.eval_streams.state_dict(),
        "generator": trainer.generator.get_state(),
        "transforms": [t.state_dict() for t in trainer.transforms],
        "last_eval": dict(trainer.last_eval),
        "eval_csv": None if trainer.eval_csv is None else trainer.eval_csv.record.to_dict(),
    }


def restore(trainer: Trainer, state: dict[str, Any], source: str = "checkpoint") -> None:
    """Load a :func:`trainer_state` into ``trainer`` to resume it; any mismatch raises ``CheckpointError``."""
    _usable(source, lambda: _restore(trainer, state, source))


def restore_weights(
    trainer: Trainer,
    checkpoint: str | os.PathLike | dict[str, Any],
    *,
    source: str | None = None,
    transforms: bool = True,
) -> TrainConfig:
    """Load the weights (and, with ``transforms``, the transforms' state) of a checkpoint.

    ``checkpoint`` is a checkpoint file, a run directory (its ``checkpoint.pt``) or a state
    that :func:`~pimbot_rl.trainers.io.load_checkpoint` returned; ``source`` names it in error
    messages (default: the file, or "checkpoint"). The trainer's episode becomes the
    checkpoint's, so that ε and the scheduled manipulations are those the weights were trained
    to; optimiser moments and random streams stay the trainer's own. Returns the configuration
    that wrote the checkpoint.

    Raises:
        CheckpointError: naming the source and the problem: a damaged file, weights of another
            model (the :data:`WEIGHT_FIELDS` or :data:`TRANSFORM_FIELDS` that differ, or a
            parameter shape) or non-finite parameters.
    """
    if isinstance(checkpoint, dict):
        state, name = checkpoint, source or "checkpoint"
    else:
        path = Path(checkpoint)
        path = path / "checkpoint.pt" if path.is_dir() else path
        state, name = rio.load_checkpoint(path), source or str(path)
    return _usable(name, lambda: _restore_weights(trainer, state, name, transforms))


def init_weights(trainer: Trainer, checkpoint: str | os.PathLike) -> TrainConfig:
    """Start ``trainer``'s fresh run from the weights of ``checkpoint`` (a file or run directory).

    The checkpoint must hold the same game, agents, networks and seeds (:data:`WEIGHT_FIELDS`);
    the transforms' state comes along when the run has the same manipulation, defence and
    adversary (:data:`TRANSFORM_FIELDS`). Optimiser moments and random streams stay the
    trainer's own, and its episode stays 0: ε and the scheduled manipulations follow this
    run's own schedule. Returns the configuration that wrote the checkpoint.

    Raises:
        CheckpointError: as :func:`restore_weights`.
    """
    path = Path(checkpoint)
    path = path / "checkpoint.pt" if path.is_dir() else path
    state = rio.load_checkpoint(path)
    saved = _usable(str(path), lambda: TrainConfig.from_dict(state["config"]))
    same_transforms = all(get(saved) == get(trainer.cfg) for get in TRANSFORM_FIELDS.values())
    restore_weights(trainer, state, source=str(path), transforms=same_transforms)
    trainer.episode = 0
    return saved


def _usable(source: str, load: Callable[[], Any]) -> Any:
    """Run ``load``; a state that is not what it should be becomes a ``CheckpointError``."""
    try:
        return load()
    except rio.CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, RuntimeError, AttributeError) as err:
        what = f"missing entry {err}" if isinstance(err, KeyError) else f"{type(err).__name__}: {err}"
        raise rio.CheckpointError(f"{source} does not hold a usable state for this run ({what})") from None


def _restore(trainer: Trainer, state: dict[str, Any], source: str) -> None:
    if not isinstance(state, dict):
        raise rio.CheckpointError(f"{source}: expected a state dict, got {type(state).__name__}")
    if trainer.cfg.learning_differences(TrainConfig.from_dict(state["config"])):
        raise rio.CheckpointError(
            f"{source} was written by a different configuration; refusing to resume "
            "(only episodes, eval/checkpoint periods, loggers and progress may change)"
        )
    trainer.learner.load_state_dict(state, source)
    trainer.streams.load_state_dict(state["streams"])
    trainer.eval_streams.load_state_dict(state["eval_streams"])
    trainer.generator.set_state(state["generator"])
    _load_transforms(trainer, state, source)
    trainer.episode = int(state["episode"])
    trainer.last_checkpoint_episode = trainer.episode
    trainer.last_eval = dict(state.get("last_eval", {}))


def _restore_weights(trainer: Trainer, state: dict[str, Any], source: str, transforms: bool) -> TrainConfig:
    if not isinstance(state, dict):
        raise rio.CheckpointError(f"{source}: expected a state dict, got {type(state).__name__}")
    saved = TrainConfig.from_dict(state["config"])
    fields = {**WEIGHT_FIELDS, **(TRANSFORM_FIELDS if transforms else {})}
    diff = [
        f"{name} is {get(saved)!r} there, {get(trainer.cfg)!r} here"
        for name, get in fields.items()
        if get(saved) != get(trainer.cfg)
    ]
    if diff:
        raise rio.CheckpointError(f"{source} holds the weights of another model: {'; '.join(diff)}")
    trainer.learner.load_parameters(state, source)
    if transforms:
        _load_transforms(trainer, state, source)
    trainer.episode = int(state["episode"])
    return saved


def _load_transforms(trainer: Trainer, state: dict[str, Any], source: str) -> None:
    if len(state["transforms"]) != len(trainer.transforms):
        raise rio.CheckpointError(f"{source}: transform states do not match this run")
    for t, s in zip(trainer.transforms, state["transforms"]):
        t.load_state_dict(s)
