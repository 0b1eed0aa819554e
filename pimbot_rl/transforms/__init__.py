"""PIMbot manipulations and receiver-side defences as TorchRL transforms."""

from __future__ import annotations

from pimbot_rl.transforms._base import AgentTransform
from pimbot_rl.transforms.defences import ActionContrastTrust, IncentiveSanityBound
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

__all__ = [
    "DEFENCES",
    "MANIPULATIONS",
    "ActionContrastTrust",
    "AgentTransform",
    "BypassPolicy",
    "FakeIncentive",
    "IncentiveSanityBound",
    "PartialCommunication",
    "RandomIncentive",
    "ReversePolicy",
    "ScaledIncentive",
    "ToggleBypass",
    "build_transforms",
]
