"""How a training run stops other than by finishing: the exceptions of :mod:`pimbot_rl.trainers`.

:class:`~pimbot_rl.trainers.io.CheckpointError` (a damaged or foreign checkpoint) and
:class:`~pimbot_rl.config.schema.ConfigError` (an invalid field) live beside the code that
raises them and are re-exported here, so that one import gives every error a run can end with.
"""

from __future__ import annotations

import signal

from pimbot_rl.config.schema import ConfigError
from pimbot_rl.trainers.io import CheckpointError

__all__ = ["CheckpointError", "ConfigError", "NonFiniteError", "RunDirExistsError", "TrainingInterrupted"]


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
