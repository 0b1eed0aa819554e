"""The pybullet robot room under its old name: see :mod:`pimbot_rl.envs.bullet`.

The robot room now lives in the package :mod:`pimbot_rl.envs.bullet` (layout, world,
controller, core, env, recording). This module re-exports the public names it had, so that
scripts written as ``from pimbot_rl.envs.bullet_room import BulletEscapeRoomEnv,
record_episode`` keep working; new code imports from :mod:`pimbot_rl.envs.bullet` (or,
lazily, from :mod:`pimbot_rl.envs`).
"""

from __future__ import annotations

from pimbot_rl.envs.bullet import (
    BulletEscapeRoomCore,
    BulletEscapeRoomEnv,
    RoomLayout,
    layout,
    record_episode,
)

# the robot's description and geometry, public here before the split too
ROBOT_URDF = layout.ROBOT_URDF
WHEEL_RADIUS = layout.WHEEL_RADIUS
WHEEL_TRACK = layout.WHEEL_TRACK
ROBOT_RADIUS = layout.ROBOT_RADIUS
robot_urdf_path = layout.robot_urdf_path

# what `from pimbot_rl.envs.bullet_room import *` gave before the split
__all__ = ["BulletEscapeRoomCore", "BulletEscapeRoomEnv", "RoomLayout", "record_episode"]
