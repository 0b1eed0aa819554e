"""Objectives (TorchRL ``LossModule``\\ s): LIO and the independent policy-gradient baseline."""

from __future__ import annotations

from pimbot_rl.objectives import functional
from pimbot_rl.objectives.lio import LIOLoss, Lookahead
from pimbot_rl.objectives.pg import PGLoss
from pimbot_rl.objectives.updates import IncentiveUpdater

__all__ = ["IncentiveUpdater", "LIOLoss", "Lookahead", "PGLoss", "functional"]
