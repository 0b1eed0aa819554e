"""PIMbot manipulations and receiver-side defences as TorchRL transforms, and the reward with incentives folded in."""

from __future__ import annotations

from pimbot_rl.transforms._base import AgentTransform
from pimbot_rl.transforms.defences import ActionContrastTrust, IncentiveSanityBound, OutcomeTrust
from pimbot_rl.transforms.learned import OBJECTIVES, LearnedIncentive, LearnedPolicy, objective_weights
from pimbot_rl.transforms.manipulations import (
    BypassPolicy,
    FakeIncentive,
    PartialCommunication,
    RandomIncentive,
    ReversePolicy,
    ScaledIncentive,
    ToggleBypass,
)
from pimbot_rl.transforms.registry import DEFENCES, MANIPULATIONS, build_transforms
from pimbot_rl.transforms.reward import IncentiveReward

__all__ = [
    "DEFENCES",
    "MANIPULATIONS",
    "OBJECTIVES",
    "ActionContrastTrust",
    "AgentTransform",
    "BypassPolicy",
    "FakeIncentive",
    "IncentiveReward",
    "IncentiveSanityBound",
    "LearnedIncentive",
    "LearnedPolicy",
    "OutcomeTrust",
    "PartialCommunication",
    "RandomIncentive",
    "ReversePolicy",
    "ScaledIncentive",
    "ToggleBypass",
    "build_transforms",
    "objective_weights",
]
