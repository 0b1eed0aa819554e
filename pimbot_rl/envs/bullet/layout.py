"""Where things are in a robot room: the robot's geometry and the zones' and slots' layout.

Pure numpy (no pybullet): :class:`RoomLayout` answers "where is robot ``i``'s slot in zone
``z``?" and "which zone is this point in?", for the world builder, the controller and the
core alike.
"""

from __future__ import annotations

import importlib.resources
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: The robot description shipped with the package.
ROBOT_URDF = "diffbot.urdf"

# Geometry of assets/diffbot.urdf (tests/envs/test_bullet_room.py checks these against it).
WHEEL_RADIUS = 0.033
WHEEL_TRACK = 0.16
ROBOT_RADIUS = 0.09
#: Height of the base's centre of mass when the robot rests on the floor: axle height plus the
#: URDF's 0.05 m offset plus ~1 mm of Bullet collision margin (measured). Spawning lower makes
#: the solver push the robot out of the floor, which turns and shifts it.
SPAWN_HEIGHT = 0.08397

#: Thickness of the walls around a room (m); the door panel sits in the wall.
WALL_THICKNESS = 0.05
#: Half extent of a zone along the direction of travel (m).
ZONE_DEPTH = 0.2


def robot_urdf_path() -> Path:
    """Path of the robot URDF inside the installed package."""
    return Path(str(importlib.resources.files("pimbot_rl") / "assets" / ROBOT_URDF))


@dataclass(frozen=True)
class RoomLayout:
    """Where the zones and the robots' slots are, in room coordinates (metres).

    Attributes:
        zone_centre: ``[3, 2]`` centres of the lever, start and door zones.
        zone_half: ``[3, 2]`` half extents of the (axis-aligned, disjoint) zone rectangles.
        slot: ``[3, N, 2]`` ``slot[z, i]`` is robot ``i``'s target point in zone ``z``.
        half_size: ``(hx, hy)`` half extents of the room inside its walls.
        spawn_yaw: heading of the robots when they are placed at the start.
        door_centre: ``(x, y)`` of the door panel in the wall behind the door zone.
        door_half: ``(hx, hy)`` half extents of the door panel.

    Examples:
        >>> import numpy as np
        >>> lay = RoomLayout.make("lanes", 2, zone_spacing=0.6, slot_spacing=0.3)
        >>> lay.slot[2].tolist(), lay.zone_of(np.array([[-0.6, 0.1], [0.0, 0.5]])).tolist()
        ([[0.6, -0.15], [0.6, 0.15]], [0, -1])
    """

    zone_centre: np.ndarray
    zone_half: np.ndarray
    slot: np.ndarray
    half_size: tuple[float, float]
    spawn_yaw: float
    door_centre: tuple[float, float]
    door_half: tuple[float, float]

    @classmethod
    def make(cls, kind: str, n_agents: int, zone_spacing: float, slot_spacing: float) -> RoomLayout:
        """Build the ``"lanes"`` or ``"triangle"`` layout for ``n_agents`` robots.

        ``"lanes"``: lever, start and door centres at ``x = -zone_spacing, 0, +zone_spacing``;
        robot ``i`` owns the lane ``y_i = (i - (N - 1) / 2) * slot_spacing`` in every zone,
        so robots never cross. ``"triangle"``: start at the bottom centre, lever top left,
        door top right, each zone a row of slots ``slot_spacing`` apart along x.

        Raises:
            ValueError: two robots' slots would overlap, two zones would touch, or ``kind``
                is neither layout.
        """
        if not slot_spacing > 2 * ROBOT_RADIUS:
            raise ValueError(
                f"slot_spacing must exceed the robot diameter {2 * ROBOT_RADIUS} m, got {slot_spacing!r}"
            )
        if not zone_spacing > 2 * ZONE_DEPTH:
            raise ValueError(
                f"zone_spacing must exceed {2 * ZONE_DEPTH} m (disjoint zones), got {zone_spacing}"
            )
        n, s = n_agents, slot_spacing
        offsets = (np.arange(n) - (n - 1) / 2) * s
        margin = 0.25
        if kind == "lanes":
            d = zone_spacing
            centre = np.array([[-d, 0.0], [0.0, 0.0], [d, 0.0]])
            half = np.tile([ZONE_DEPTH, n * s / 2], (3, 1))
            slot = centre[:, None, :] + np.stack([np.zeros(n), offsets], -1)[None]
            half_size = (d + ZONE_DEPTH + margin, n * s / 2 + margin)
            yaw = 0.0
            door = ((half_size[0] + WALL_THICKNESS, 0.0), (WALL_THICKNESS, n * s / 2))
        elif kind == "triangle":
            dx = n * s / 2 + 0.1
            h = zone_spacing / 2 + 0.1
            centre = np.array([[-dx, h], [0.0, -h], [dx, h]])
            half = np.tile([n * s / 2, ZONE_DEPTH], (3, 1))
            slot = centre[:, None, :] + np.stack([offsets, np.zeros(n)], -1)[None]
            half_size = (dx + n * s / 2 + margin, h + ZONE_DEPTH + margin)
            yaw = math.pi / 2
            door = ((dx, half_size[1] + WALL_THICKNESS), (n * s / 2, WALL_THICKNESS))
        else:
            raise ValueError(f"layout must be 'lanes' or 'triangle', got {kind!r}")
        return cls(centre, half, slot, half_size, yaw, *door)

    def zone_of(self, xy: np.ndarray) -> np.ndarray:
        """Zone index (0, 1, 2) of every local point ``[..., 2]``, or -1 outside all zones."""
        inside = (np.abs(xy[..., None, :] - self.zone_centre) <= self.zone_half).all(-1)
        return np.where(inside.any(-1), inside.argmax(-1), -1)
