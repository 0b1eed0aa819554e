"""Batched multi-agent social-dilemma environments (TorchRL ``EnvBase``)."""

from __future__ import annotations

from pimbot_rl.envs import rules
from pimbot_rl.envs.common import GameCore, SocialDilemmaEnv, StepOutput
from pimbot_rl.envs.escape_room import EscapeRoomCore, EscapeRoomEnv
from pimbot_rl.envs.ipd import IPDCore, IteratedPrisonersDilemmaEnv
from pimbot_rl.envs.pettingzoo import escape_room_parallel_env, ipd_parallel_env

__all__ = [
    "EscapeRoomCore",
    "EscapeRoomEnv",
    "GameCore",
    "IPDCore",
    "IteratedPrisonersDilemmaEnv",
    "SocialDilemmaEnv",
    "StepOutput",
    "escape_room_parallel_env",
    "ipd_parallel_env",
    "rules",
]


def __getattr__(name: str):
    # The pybullet room is imported lazily so that the abstract envs never pay for pybullet.
    if name in ("BulletEscapeRoomEnv", "BulletEscapeRoomCore"):
        from pimbot_rl.envs import bullet

        return getattr(bullet, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
