"""Objectives (TorchRL ``LossModule`` subclasses): LIO and the independent policy-gradient baseline.

``pg`` (PGLoss, the policy-gradient part) <- ``lio`` (LIOLoss, which adds incentives and the
lookahead of ``lookahead``) <- ``updates`` (the incentive optimisers); ``functional`` holds the
tensor maths they share, ``episodes`` the layout of a batch's episodes (a collector's batch, laid
out one episode per row).
"""

from __future__ import annotations

from pimbot_rl.objectives import episodes, functional, lookahead
from pimbot_rl.objectives.episodes import align_episodes, first_episode
from pimbot_rl.objectives.lio import LIOLoss
from pimbot_rl.objectives.lookahead import LOOKAHEAD_MODES, Lookahead
from pimbot_rl.objectives.pg import PGLoss
from pimbot_rl.objectives.updates import IncentiveUpdater

__all__ = [
    "LOOKAHEAD_MODES",
    "IncentiveUpdater",
    "LIOLoss",
    "Lookahead",
    "PGLoss",
    "align_episodes",
    "episodes",
    "first_episode",
    "functional",
    "lookahead",
]
