"""Escape Room ER(N, M) with pybullet-simulated differential-drive robots.

The PIMbot paper ran Escape Room with TurtleBot3 robots in Gazebo. This module is the
pybullet counterpart of :mod:`pimbot_rl.envs.escape_room`: same keys, same specs, same rules
(:func:`pimbot_rl.envs.rules.escape_room_step`), but *where a robot is* comes from the
physics, not from its action.

=====================  ==========================================================
Agents                 ``N >= 2`` robots (``assets/diffbot.urdf``: a TurtleBot3-Burger-
                       like body, two velocity-controlled wheels, two ball casters) in
                       one group ``"agents"``
Actions                ``("agents", "action")`` Categorical(3) ``[*B, N]``: the target
                       zone, 0 = lever, 1 = start, 2 = door
Incentives (input)     ``("agents", "incentive")`` ``[*B, N, N]`` (optional), as in
                       :class:`~pimbot_rl.envs.EscapeRoomEnv`
Observation            ``("agents", "observation")`` ``[*B, N, 4N - 1]`` built by
                       :func:`~pimbot_rl.envs.rules.escape_room_observation` from the
                       zones the robots *reached* and the running totals given
Reward                 ``("agents", "reward")`` ``[*B, N, 1]``: the rules applied to
                       (zone before, zone reached): +10 through an open door, 0 if the
                       robot ends in the zone it started the step in, -1 otherwise
Door                   open iff at least M robots *reached* the lever on this step
Episode end            as in EscapeRoomEnv (terminated / truncated at ``max_steps``)
Extras                 those of EscapeRoomEnv (``position``, ``total_given``,
                       ``door_open``) plus ``("agents", "energy")`` ``[*B, N, 1]`` (J),
                       ``("agents", "distance")`` ``[*B, N, 1]`` (m) and
                       ``("agents", "blocked")`` ``[*B, N, 1]`` bool
=====================  ==========================================================

One env step
    Every robot of every room drives to *its own slot* in its target zone (slot ``i`` of
    a zone belongs to robot ``i``, so robots that pick the same zone never aim at the same
    point) with a closed-loop go-to-goal controller, run at every physics tick: it drives
    forwards or backwards (whichever needs the smaller turn), steers with a proportional
    heading law, turns on the spot while its heading error exceeds ``turn_in_place``,
    brakes along ``v <= sqrt(2 a d)`` and stops within ``arrive_tolerance`` of its slot (or
    when it drives past the slot closer than three times that). A robot that has stopped
    for ``settle_time`` is *parked*: put to sleep, so Bullet no longer simulates it until
    another robot hits it. The step ends when every robot is parked or stalled (no
    progress for ``stall_time``), or after ``max_drive_time`` of simulated time. Then each
    robot's zone is read from its base position. A robot already at its slot does not move.

Zone rule for robots that end in no zone
    Zones are disjoint rectangles. A robot whose base ends outside every zone (it was
    blocked on the way, or the time ran out) **counts as still being in the zone it left**:
    the move failed, so it gets the "stayed" reward (0), it does not count at the lever and
    it is not through the door. Its physical pose is kept; the next step drives it on from
    where it really is. A robot that ends in a zone other than its target (pushed, or still
    crossing the start zone when the time ran out) counts as being in that zone.
    ``("agents", "blocked")`` is true whenever the zone reached differs from the target.

Collisions
    Robots, walls and floor are rigid bodies and collide for real: a robot can push
    another one out of its slot or off its path (a parked robot that is hit wakes up and
    drives back to its slot), and two robots driving into each other can stall. The
    controller does not plan around other robots; it keeps steering at its slot until it
    arrives, stalls or runs out of time, and the zone rule above decides the outcome. With
    the default ``layout="lanes"`` (lever, start and door on a line, every robot driving
    in its own lane) the robots of a room never touch, so the game is exactly the abstract
    one; ``layout="triangle"`` (start at the bottom, lever and door in the top corners,
    slots in rows) makes paths cross, and robots collide and sometimes block each other.
    :attr:`BulletEscapeRoomCore.last_step_info` says which robots came within contact
    range of another robot or a wall during the last step.

Physics
    Time step 1/20 s (control at the same rate), 10 solver iterations, robots at up to
    0.45 m/s (about twice a TurtleBot3 Burger) in rooms of 2.1 m x 1.1 m (N = 2), so a move
    to a neighbouring zone takes ~1.5 s of simulated time. ``energy`` is the mechanical
    work of both wheel motors, ``sum |torque * joint velocity| * dt`` over the ticks
    (braking counts too); ``distance`` is the length of the base's path on the floor.

Batching
    ``batch_size=[*B]`` rooms live side by side in *one* pybullet client (a grid, each
    room walled in) and are stepped together by one ``stepSimulation`` loop; all wheel
    commands are computed with batched numpy maths. The solver runs a fixed number of
    iterations and parked robots are frozen, so a room's outcome does not depend on the
    other rooms of the batch (equal to ~1e-12 m for rooms without collisions). A trainer
    can drive :class:`BulletEscapeRoomCore` directly, exactly like
    :class:`~pimbot_rl.envs.EscapeRoomCore` (any batch shape, flattened internally).

Version History:
    * v0: first release.
"""

from __future__ import annotations

import functools
import importlib.resources
import importlib.util
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pybullet
import torch
from pybullet_utils import bullet_client
from tensordict import TensorDictBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.envs.common import GameCore, SocialDilemmaEnv, State, StepOutput, _check_int
from pimbot_rl.envs.games import ESCAPE_ROOM

__all__ = ["BulletEscapeRoomCore", "BulletEscapeRoomEnv", "RoomLayout", "record_episode"]

#: The robot description shipped with the package.
ROBOT_URDF = "diffbot.urdf"

# Geometry of assets/diffbot.urdf (tests/envs/test_bullet_room.py checks these against it).
WHEEL_RADIUS = 0.033
WHEEL_TRACK = 0.16
ROBOT_RADIUS = 0.09
#: Height of the base's centre of mass when the robot rests on the floor: axle height plus the
#: URDF's 0.05 m offset plus ~1 mm of Bullet collision margin (measured). Spawning lower makes
#: the solver push the robot out of the floor, which turns and shifts it.
_SPAWN_HEIGHT = 0.08397

_SLEEP_THRESHOLD = 0.1
_WALL_THICKNESS = 0.05
_WALL_HEIGHT = 0.2
_ROOM_GAP = 0.3
_ZONE_DEPTH = 0.2  # half extent of a zone along the direction of travel
_ZONE_COLOURS = ((0.85, 0.25, 0.2, 1.0), (0.55, 0.6, 0.7, 1.0), (0.2, 0.7, 0.3, 1.0))
_DOOR_CLOSED = (0.6, 0.15, 0.1, 1.0)
_DOOR_OPEN = (0.3, 0.95, 0.4, 1.0)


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
        """
        n, s = n_agents, slot_spacing
        offsets = (np.arange(n) - (n - 1) / 2) * s
        margin = 0.25
        if kind == "lanes":
            d = zone_spacing
            centre = np.array([[-d, 0.0], [0.0, 0.0], [d, 0.0]])
            half = np.tile([_ZONE_DEPTH, n * s / 2], (3, 1))
            slot = centre[:, None, :] + np.stack([np.zeros(n), offsets], -1)[None]
            half_size = (d + _ZONE_DEPTH + margin, n * s / 2 + margin)
            yaw = 0.0
            door = ((half_size[0] + _WALL_THICKNESS, 0.0), (_WALL_THICKNESS, n * s / 2))
        elif kind == "triangle":
            dx = n * s / 2 + 0.1
            h = zone_spacing / 2 + 0.1
            centre = np.array([[-dx, h], [0.0, -h], [dx, h]])
            half = np.tile([n * s / 2, _ZONE_DEPTH], (3, 1))
            slot = centre[:, None, :] + np.stack([offsets, np.zeros(n)], -1)[None]
            half_size = (dx + n * s / 2 + margin, h + _ZONE_DEPTH + margin)
            yaw = math.pi / 2
            door = ((dx, half_size[1] + _WALL_THICKNESS), (n * s / 2, _WALL_THICKNESS))
        else:
            raise ValueError(f"layout must be 'lanes' or 'triangle', got {kind!r}")
        return cls(centre, half, slot, half_size, yaw, *door)

    def zone_of(self, xy: np.ndarray) -> np.ndarray:
        """Zone index (0, 1, 2) of every local point ``[..., 2]``, or -1 outside all zones."""
        inside = (np.abs(xy[..., None, :] - self.zone_centre) <= self.zone_half).all(-1)
        return np.where(inside.any(-1), inside.argmax(-1), -1)


class BulletEscapeRoomCore(GameCore):
    """ER(N, M) dynamics with the robots' zones computed by pybullet (module docstring).

    The core owns one pybullet client (``DIRECT`` mode, private, so several cores coexist
    in a process). The physical world is (re)built on a reset whose batch size differs from
    the current one; ``B = prod(batch_shape)`` rooms are laid out in a grid. The core is
    *stateful*: ``state`` must be the latest state it returned.

    State: ``position`` ``[*B, N]`` (the zones counted by the rules), ``total_given``
    ``[*B, N, N]``, ``t`` ``[*B]`` and ``pose`` ``[*B, N, 3]`` (room-local x, y, yaw).

    Args:
        n_agents: N, at least 2.
        min_at_lever: M, with ``1 <= M < N``.
        max_steps: episode limit T.
        randomize: place the robots in uniformly random zones at reset (same draws from the
            generator as :class:`~pimbot_rl.envs.EscapeRoomCore`).

    Keyword Args:
        layout: ``"lanes"`` (default, collision-free) or ``"triangle"`` (crossing paths).
        zone_spacing: distance between neighbouring zone centres (m, > 0.4).
        slot_spacing: distance between the slots of two robots in a zone (m).
        time_step: physics time step = control period (s). 1/20 s keeps a parked robot
            still to ~1 mm per 5 s and drives straight to 0.02 rad; 1/15 s does not.
        max_drive_time: simulated time limit of one env step (s).
        max_speed: top linear speed (m/s; a real TurtleBot3 Burger does 0.22, the wheels'
            velocity limit allows 15 rad/s x 0.033 m = 0.495).
        max_turn_rate: top turn rate (rad/s).
        deceleration: braking profile ``v <= sqrt(2 a d)`` towards the slot (m/s^2).
        heading_gain: proportional heading gain (1/s).
        turn_in_place: heading error above which the robot turns on the spot (rad).
        arrive_tolerance: distance to the slot at which a robot stops (m).
        stall_time: a robot without progress for this long counts as stalled (s).
        settle_time: an arrived robot brakes this long before it is parked (s).
        wheel_torque: torque limit of the wheel motors (N m; the URDF's effort limit).
        solver_iterations: pybullet constraint-solver iterations.

    Examples:
        >>> import torch
        >>> core = BulletEscapeRoomCore(2, 1)
        >>> s = core.reset(None, None, torch.device("cpu"), None, torch.Size([2]))
        >>> s, out = core.step(s, torch.tensor([[0, 2], [1, 1]]), torch.zeros(2, 2, 2))
        >>> s["position"].tolist(), out.reward.tolist(), out.terminated.tolist()
        ([[0, 2], [1, 1]], [[-1.0, 10.0], [0.0, 0.0]], [True, False])
    """

    n_actions = rules.N_POSITIONS
    game = ESCAPE_ROOM
    stay_action = ESCAPE_ROOM.stay_action

    def __init__(
        self,
        n_agents: int,
        min_at_lever: int,
        max_steps: int = 5,
        randomize: bool = False,
        *,
        layout: str = "lanes",
        zone_spacing: float = 0.6,
        slot_spacing: float = 0.3,
        time_step: float = 1.0 / 20.0,
        max_drive_time: float = 6.0,
        max_speed: float = 0.45,
        max_turn_rate: float = 3.0,
        deceleration: float = 1.5,
        heading_gain: float = 5.0,
        turn_in_place: float = 0.35,
        arrive_tolerance: float = 0.04,
        stall_time: float = 1.0,
        settle_time: float = 0.1,
        wheel_torque: float = 0.3,
        solver_iterations: int = 10,
    ) -> None:
        rules.validate_escape_room(n_agents, min_at_lever)
        self.n_agents = n_agents
        self.min_at_lever = min_at_lever
        self.max_steps = _check_int("max_steps", max_steps, 1)
        self.randomize = bool(randomize)
        self.obs_dim = rules.escape_room_obs_dim(n_agents)
        positive = {
            "zone_spacing": zone_spacing,
            "time_step": time_step,
            "max_drive_time": max_drive_time,
            "max_speed": max_speed,
            "max_turn_rate": max_turn_rate,
            "deceleration": deceleration,
            "heading_gain": heading_gain,
            "turn_in_place": turn_in_place,
            "arrive_tolerance": arrive_tolerance,
            "stall_time": stall_time,
            "settle_time": settle_time,
            "wheel_torque": wheel_torque,
        }
        for name, value in positive.items():
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value <= 0
            ):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not slot_spacing > 2 * ROBOT_RADIUS:
            raise ValueError(
                f"slot_spacing must exceed the robot diameter {2 * ROBOT_RADIUS} m, got {slot_spacing!r}"
            )
        if not zone_spacing > 2 * _ZONE_DEPTH:
            raise ValueError(
                f"zone_spacing must exceed {2 * _ZONE_DEPTH} m (disjoint zones), got {zone_spacing}"
            )
        self.layout = RoomLayout.make(layout, n_agents, zone_spacing, slot_spacing)
        self.layout_name = layout
        self.time_step = float(time_step)
        self.max_ticks = max(1, round(max_drive_time / time_step))
        self.stall_ticks = max(1, round(stall_time / time_step))
        self.settle_ticks = max(1, round(settle_time / time_step))
        self.max_speed = float(max_speed)
        self.max_turn_rate = float(max_turn_rate)
        self.deceleration = float(deceleration)
        self.heading_gain = float(heading_gain)
        self.turn_in_place = float(turn_in_place)
        self.arrive_tolerance = float(arrive_tolerance)
        self.wheel_torque = float(wheel_torque)
        self.solver_iterations = _check_int("solver_iterations", solver_iterations, 1)
        #: Called every ``frame_every`` control ticks during a step (``record_episode``).
        self.frame_hook: Callable[[], None] | None = None
        self.frame_every = 3
        #: Diagnostics of the last step (numpy, flat over rooms): ``ticks``, ``collided``.
        self.last_step_info: dict[str, Any] = {}
        self._client: bullet_client.BulletClient | None = None
        self._n_rooms = 0

    # ------------------------------------------------------------------ world
    def _build_world(self, n_rooms: int) -> None:
        if self._client is None:
            self._client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        c = self._client
        c.resetSimulation()
        c.setGravity(0, 0, -9.81)
        c.setTimeStep(self.time_step)
        # A zero residual threshold makes the solver always run all its iterations: with the
        # default early exit, a collision in one room changes the iteration count, and so the
        # results, of every other room of the batch.
        c.setPhysicsEngineParameter(
            numSolverIterations=self.solver_iterations,
            solverResidualThreshold=0.0,
            deterministicOverlappingPairs=1,
        )
        # Hot-path functions bound once: BulletClient.__getattr__ builds a partial per call.
        self._get_pose = c.getBasePositionAndOrientation
        self._get_joints = c.getJointStates
        self._set_motors = c.setJointMotorControlArray
        self._step_sim = c.stepSimulation
        self._change_dynamics = c.changeDynamics

        n, lay = self.n_agents, self.layout
        hx, hy = lay.half_size
        n_cols = math.ceil(math.sqrt(n_rooms))
        pitch = np.array([2 * hx + 2 * _WALL_THICKNESS + _ROOM_GAP, 2 * hy + 2 * _WALL_THICKNESS + _ROOM_GAP])
        idx = np.arange(n_rooms)
        self._origin = np.stack([idx % n_cols, idx // n_cols], -1) * pitch  # [B, 2]

        floor = c.createCollisionShape(pybullet.GEOM_PLANE)
        c.createMultiBody(0, floor, -1, [0, 0, 0])
        t, h = _WALL_THICKNESS, _WALL_HEIGHT
        wall_half = [[hx + 2 * t, t, h / 2], [hx + 2 * t, t, h / 2], [t, hy, h / 2], [t, hy, h / 2]]
        wall_pos = [
            [0, hy + t, h / 2],
            [0, -hy - t, h / 2],
            [hx + t, 0, h / 2],
            [-hx - t, 0, h / 2],
        ]
        wall_col = c.createCollisionShapeArray(
            [pybullet.GEOM_BOX] * 4, halfExtents=wall_half, collisionFramePositions=wall_pos
        )
        wall_vis = c.createVisualShapeArray(
            [pybullet.GEOM_BOX] * 4, halfExtents=wall_half, visualFramePositions=wall_pos
        )
        floor_vis = c.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=[hx, hy, 0.001], rgbaColor=[0.92, 0.92, 0.9, 1]
        )
        zone_vis = [
            c.createVisualShape(
                pybullet.GEOM_BOX,
                halfExtents=[*lay.zone_half[z], 0.002],
                rgbaColor=_ZONE_COLOURS[z],
            )
            for z in range(3)
        ]
        # The door: a panel in the wall behind the door zone, coloured by door_open.
        door_vis = c.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=[*lay.door_half, h / 2 + 0.01], rgbaColor=_DOOR_CLOSED
        )
        self._door_bodies = []
        for b in range(n_rooms):
            ox, oy = self._origin[b]
            c.createMultiBody(0, wall_col, wall_vis, [ox, oy, 0])
            c.createMultiBody(0, -1, floor_vis, [ox, oy, 0.001])
            for z in range(3):
                cx, cy = lay.zone_centre[z]
                c.createMultiBody(0, -1, zone_vis[z], [ox + cx, oy + cy, 0.003])
            px, py = lay.door_centre
            self._door_bodies.append(c.createMultiBody(0, -1, door_vis, [ox + px, oy + py, h / 2]))
        self._door_shown = np.zeros(n_rooms, dtype=bool)

        urdf = str(robot_urdf_path())
        # Load every robot at its own start slot: robots loaded on top of each other would
        # leave contact manifolds behind that perturb the first steps after the teleport.
        orn = pybullet.getQuaternionFromEuler([0, 0, lay.spawn_yaw])
        self._robots = np.array(
            [
                c.loadURDF(
                    urdf,
                    [*(self._origin[b] + lay.slot[rules.START, i]), WHEEL_RADIUS],
                    orn,
                    flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                )
                for b in range(n_rooms)
                for i in range(n)
            ]
        )
        self._robot_ids = [int(r) for r in self._robots]
        wheels = [
            j
            for j in range(c.getNumJoints(int(self._robots[0])))
            if c.getJointInfo(int(self._robots[0]), j)[2] == pybullet.JOINT_REVOLUTE
        ]
        self._wheels = wheels  # [left, right]
        # The URDF's velocity limit (rad/s); commands are scaled to stay below it.
        self.max_wheel_speed = float(c.getJointInfo(self._robot_ids[0], wheels[0])[11])
        for body in self._robot_ids:
            # pybullet starts every joint with a velocity motor; make it ours.
            self._set_motors(
                body,
                wheels,
                pybullet.VELOCITY_CONTROL,
                targetVelocities=[0.0, 0.0],
                forces=[self.wheel_torque] * 2,
            )
            # Parked robots sleep: Bullet skips them until a command or a collision wakes them.
            # The sleep threshold (summed squared velocities of all dofs) is raised above the
            # default 0.01 so that a parked robot still rocking a little on its casters after
            # braking (pitch rate ~0.1 rad/s) stays asleep; a driving robot (wheels at several
            # rad/s) is far above it.
            c.changeDynamics(
                body,
                -1,
                sleepThreshold=_SLEEP_THRESHOLD,
                activationState=pybullet.ACTIVATION_STATE_ENABLE_SLEEPING,
            )
        self._n_rooms = n_rooms

    def _place(self, rooms: np.ndarray, zones: np.ndarray) -> None:
        """Teleport the robots of ``rooms`` (``[K]``) to their slots of ``zones`` (``[K, N]``)."""
        c, lay, n = self._client, self.layout, self.n_agents
        orn = pybullet.getQuaternionFromEuler([0, 0, lay.spawn_yaw])
        for b, zs in zip(rooms.tolist(), zones.tolist()):
            for i, z in enumerate(zs):
                body = int(self._robots[b * n + i])
                x, y = self._origin[b] + lay.slot[z, i]
                c.resetBasePositionAndOrientation(body, [x, y, _SPAWN_HEIGHT], orn)
                c.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0])
                for j in self._wheels:
                    c.resetJointState(body, j, 0.0, 0.0)
                self._set_motors(
                    body,
                    self._wheels,
                    pybullet.VELOCITY_CONTROL,
                    targetVelocities=[0.0, 0.0],
                    forces=[self.wheel_torque] * 2,
                )
                self._sleep(body)

    def _sleep(self, body: int) -> None:
        # Bullet keeps a body asleep only while it is (nearly) still, so the residual velocity
        # of the braking robot (a few mm/s after ``settle_time``) is removed first.
        c = self._client
        c.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        for j, (q, *_) in zip(self._wheels, self._get_joints(body, self._wheels)):
            c.resetJointState(body, j, q, 0.0)
        self._change_dynamics(body, -1, activationState=pybullet.ACTIVATION_STATE_SLEEP)

    def _wake(self, body: int) -> None:
        self._change_dynamics(body, -1, activationState=pybullet.ACTIVATION_STATE_WAKE_UP)

    def _read_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """World ``xy`` ``[R, 2]`` and ``yaw`` ``[R]`` of every robot (R = rooms x N)."""
        raw = np.array([p + q for p, q in map(self._get_pose, self._robot_ids)])
        # Yaw of a robot that stays upright (|roll|, |pitch| < 0.02 rad): the heading error
        # of ignoring the tilt is second order in it.
        return raw[:, :2], 2 * np.arctan2(raw[:, 5], raw[:, 6])

    def _local_poses(self) -> np.ndarray:
        xy, yaw = self._read_poses()
        local = xy - np.repeat(self._origin, self.n_agents, 0)
        return np.concatenate([local, yaw[:, None]], -1).reshape(self._n_rooms, self.n_agents, 3)

    # ------------------------------------------------------------- GameCore
    def initial_state(
        self, batch_shape: torch.Size, device: torch.device, generator: torch.Generator | None
    ) -> State:
        """A full reset (see :meth:`reset`): every robot back at its start pose."""
        return self.reset(None, None, device, generator, batch_shape)

    def reset(
        self,
        state: State | None,
        mask: torch.Tensor | None,
        device: torch.device,
        generator: torch.Generator | None,
        batch_shape: torch.Size,
    ) -> State:
        """Reset the rooms where ``mask`` is true by teleporting only *their* robots.

        A reset of every room (``state`` or ``mask`` None) with a new batch size rebuilds
        the physical world for ``prod(batch_shape)`` rooms.
        """
        batch_shape = torch.Size(batch_shape)
        n_rooms = math.prod(batch_shape)
        shape = (*batch_shape, self.n_agents)
        if self.randomize:
            fresh = torch.randint(0, rules.N_POSITIONS, shape, generator=generator, device=device)
        else:
            fresh = torch.full(shape, rules.START, dtype=torch.int64, device=device)
        full = state is None or mask is None
        if full:
            if n_rooms != self._n_rooms or self._client is None:
                self._build_world(n_rooms)
            position = fresh
            total_given = torch.zeros((*shape, self.n_agents), device=device)
            t = torch.zeros(batch_shape, dtype=torch.int64, device=device)
            rooms = np.arange(n_rooms)
        else:
            if n_rooms != self._n_rooms:
                raise ValueError(
                    f"partial reset with batch_shape {tuple(batch_shape)} on a world of {self._n_rooms} rooms"
                )
            mask = mask.to(device).reshape(batch_shape).bool()
            position = torch.where(mask.unsqueeze(-1), fresh, state["position"])
            total_given = torch.where(mask[..., None, None], 0.0, state["total_given"])
            t = torch.where(mask, 0, state["t"])
            rooms = np.flatnonzero(mask.reshape(-1).cpu().numpy())
        flat = position.reshape(n_rooms, self.n_agents).cpu().numpy()
        self._place(rooms, flat[rooms])
        self._show_door(rooms, np.zeros(len(rooms), dtype=bool))
        pose = torch.as_tensor(self._local_poses(), dtype=torch.float32, device=device)
        return {
            "position": position,
            "total_given": total_given,
            "t": t,
            "pose": pose.reshape(*shape, 3),
        }

    def observe(self, state: State) -> torch.Tensor:
        """``[*B, N, 4N - 1]`` observations of the zones counted by the rules."""
        return rules.escape_room_observation(state["position"], state["total_given"])

    def step(self, state: State, action: torch.Tensor, incentive: torch.Tensor) -> tuple[State, StepOutput]:
        """Drive every robot to its target zone, then apply the rules to the zones reached."""
        batch_shape = state["t"].shape
        n_rooms, n = math.prod(batch_shape), self.n_agents
        if tuple(action.shape) != (*batch_shape, n) or n_rooms != self._n_rooms:
            raise ValueError(
                f"action must have shape {[*batch_shape, n]} for a world of {self._n_rooms} "
                f"rooms, got {list(action.shape)}"
            )
        device = state["position"].device
        target = action.reshape(n_rooms, n).long().cpu().numpy()
        previous = state["position"].reshape(n_rooms, n).cpu().numpy()
        energy, distance = self._drive(target)
        local = self._local_poses()  # [B, N, 3]
        zone = self.layout.zone_of(local[..., :2])
        reached = np.where(zone < 0, previous, zone)

        reached_t = torch.as_tensor(reached, device=device).reshape(*batch_shape, n)
        out = rules.escape_room_step(state["position"], reached_t, self.min_at_lever)
        self._show_door(np.arange(n_rooms), out.door_open.reshape(-1).cpu().numpy())
        new_state = {
            "position": out.position,
            "total_given": state["total_given"] + rules.off_diagonal(incentive),
            "t": state["t"] + 1,
            "pose": torch.as_tensor(local, dtype=torch.float32, device=device).reshape(*batch_shape, n, 3),
        }

        def per_agent(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
            return torch.as_tensor(x, device=device).to(dtype).reshape(*batch_shape, n, 1)

        extras = self._extras(new_state, out.door_open)
        extras[keys.ENERGY] = per_agent(energy, torch.float32)
        extras[keys.DISTANCE] = per_agent(distance, torch.float32)
        extras[keys.BLOCKED] = per_agent(reached != target, torch.bool)
        return new_state, StepOutput(out.reward, out.terminated, extras)

    # ------------------------------------------------------------- physics
    def _drive(self, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run the control loop until every robot is settled; energy and distance ``[R]``.

        Per control tick (= one ``stepSimulation`` of ``time_step``): read every pose, compute
        every wheel command with batched numpy maths, send them to the robots still driving,
        step the physics once and integrate ``|torque * velocity| * dt`` of their wheels.
        A robot that has arrived brakes for ``settle_ticks`` ticks and is then *parked*: put
        to sleep, so that Bullet stops simulating it (it wakes if another robot hits it).
        Parked robots are frozen, so a room's result does not depend on how long the other
        rooms of the batch keep the loop running.
        """
        n, n_rooms = self.n_agents, self._n_rooms
        n_robots = n * n_rooms
        origin = np.repeat(self._origin, n, 0)  # [R, 2]
        goal = origin + self.layout.slot[target.reshape(-1), np.tile(np.arange(n), n_rooms)]
        dt, tol, decel = self.time_step, self.arrive_tolerance, 2 * self.deceleration
        vmax, wmax, gain = self.max_speed, self.max_turn_rate, self.heading_gain
        stall = self.stall_ticks
        k_track = WHEEL_TRACK / 2
        wall = np.array(self.layout.half_size) - ROBOT_RADIUS - 0.01
        touch2 = (2 * ROBOT_RADIUS + 0.01) ** 2
        not_self = ~np.eye(n, dtype=bool)
        energy = np.zeros(n_robots)
        distance = np.zeros(n_robots)
        collided = np.zeros(n_robots, dtype=bool)
        best = np.full(n_robots, np.inf)
        last_progress = np.zeros(n_robots, dtype=np.int64)
        arrived_for = np.zeros(n_robots, dtype=np.int64)
        wheel = np.zeros((n_robots, 2))
        forces = [self.wheel_torque] * 2
        control = pybullet.VELOCITY_CONTROL
        set_motors, get_joints, wheels = self._set_motors, self._get_joints, self._wheels
        robots = self._robot_ids

        xy, yaw = self._read_poses()
        delta = goal - xy
        d = np.hypot(delta[:, 0], delta[:, 1])
        # Robots already at their slot (within the arrival hysteresis) stay parked; the others
        # are woken up.
        parked = d < 3 * tol
        for k in np.flatnonzero(~parked).tolist():
            self._wake(robots[k])
        parked_xy = xy.copy()
        just_parked = np.zeros(n_robots, dtype=bool)
        active = np.flatnonzero(~parked)
        active_ids = [robots[k] for k in active.tolist()]
        # Forwards or backwards, chosen once per step: whichever needs the smaller turn.
        reverse = np.abs(_wrap(np.arctan2(delta[:, 1], delta[:, 0]) - yaw)) > math.pi / 2
        yaw_offset = np.where(reverse, math.pi, 0.0)
        sign = np.where(reverse, -1.0, 1.0)
        tol3, half_pi, limit = 3 * tol, math.pi / 2, self.max_wheel_speed * WHEEL_RADIUS
        tick = 0
        while True:
            # A parked robot that moved was hit and woken by Bullet: control it again. It must
            # arrive and settle anew before it is parked again.
            # (Bullet still integrates a body on the step it is put to sleep, so a parked
            # robot's reference pose is read one tick after parking.)
            parked_xy[just_parked] = xy[just_parked]
            woken = parked & ~just_parked & (xy != parked_xy).any(-1)
            arrived_for[woken] = 0
            err = np.arctan2(delta[:, 1], delta[:, 0]) - yaw - yaw_offset
            err = (err + math.pi) % (2 * math.pi) - math.pi
            abs_err = np.abs(err)
            near = d < tol3
            # Arrived: within the tolerance, or driving past the slot close by (the slot is
            # behind); the hysteresis keeps a robot that is nudged a little from restarting.
            arrived = np.where(arrived_for > 0, near, (d < tol) | (near & (abs_err > half_pi)))
            arrived_for = (arrived_for + 1) * arrived
            park = ~parked & (arrived_for > self.settle_ticks)
            progress = d + 0.1 * abs_err
            improved = progress < best - 5e-3
            best = np.where(improved, progress, best)
            last_progress = np.where(improved, tick, last_progress)
            pts = xy.reshape(n_rooms, n, 2)
            gap2 = ((pts[:, :, None] - pts[:, None]) ** 2).sum(-1)
            collided |= ((gap2 < touch2) & not_self).any(-1).reshape(-1) | (np.abs(xy - origin) > wall).any(
                -1
            )
            if (park | woken).any():
                for k in np.flatnonzero(park).tolist():
                    self._sleep(robots[k])
                parked = (parked & ~woken) | park
                active = np.flatnonzero(~parked)
                active_ids = [robots[k] for k in active.tolist()]
            just_parked = park
            if tick == self.max_ticks or (parked | (tick - last_progress >= stall)).all():
                break
            # Unicycle command (v, w) -> wheel speeds, scaled together on saturation so that
            # the curvature is kept; arrived robots brake, misaligned ones turn on the spot.
            speed = np.minimum(vmax, np.sqrt(decel * d)) * np.cos(err) * sign
            speed[(abs_err > self.turn_in_place) | arrived] = 0.0
            turn = np.minimum(np.maximum(gain * err, -wmax), wmax) * k_track
            turn[arrived] = 0.0
            scale = np.minimum(1.0, limit / (np.abs(speed) + np.abs(turn) + 1e-9)) / WHEEL_RADIUS
            wheel[:, 0] = (speed - turn) * scale
            wheel[:, 1] = (speed + turn) * scale
            for body, w in zip(active_ids, wheel[active].tolist()):
                set_motors(body, wheels, control, targetVelocities=w, forces=forces)
            self._step_sim()
            energy[active] += dt * np.array(
                [
                    abs(s0[1] * s0[3]) + abs(s1[1] * s1[3])
                    for s0, s1 in (get_joints(body, wheels) for body in active_ids)
                ]
            )
            tick += 1
            if self.frame_hook is not None and tick % self.frame_every == 0:
                self.frame_hook()
            xy_new, yaw = self._read_poses()
            step = xy_new - xy
            distance += np.hypot(step[:, 0], step[:, 1])
            xy = xy_new
            delta = goal - xy
            d = np.hypot(delta[:, 0], delta[:, 1])
        for body in active_ids:  # stalled or out of time: stop where they are
            set_motors(body, wheels, control, targetVelocities=[0.0, 0.0], forces=forces)
        self.last_step_info = {"ticks": tick, "sim_time": tick * dt, "collided": collided}
        return energy, distance

    def _show_door(self, rooms: np.ndarray, is_open: np.ndarray) -> None:
        changed = self._door_shown[rooms] != is_open
        for b, now_open in zip(rooms[changed].tolist(), is_open[changed].tolist()):
            colour = _DOOR_OPEN if now_open else _DOOR_CLOSED
            self._client.changeVisualShape(self._door_bodies[b], -1, rgbaColor=colour)
            self._door_shown[b] = now_open

    # -------------------------------------------------------------- extras
    @staticmethod
    def _extras(state: State, door_open: torch.Tensor) -> dict:
        return {
            keys.POSITION: state["position"].clone(),
            keys.TOTAL_GIVEN: state["total_given"].clone(),
            keys.DOOR_OPEN: door_open.unsqueeze(-1),
        }

    def extra_specs(self) -> dict:
        n = self.n_agents
        return {
            keys.POSITION: Categorical(rules.N_POSITIONS, shape=(n,), dtype=torch.int64),
            keys.TOTAL_GIVEN: Unbounded(shape=(n, n), dtype=torch.float32),
            keys.DOOR_OPEN: Categorical(2, shape=(1,), dtype=torch.bool),
            keys.ENERGY: Unbounded(shape=(n, 1), dtype=torch.float32),
            keys.DISTANCE: Unbounded(shape=(n, 1), dtype=torch.float32),
            keys.BLOCKED: Categorical(2, shape=(n, 1), dtype=torch.bool),
        }

    def initial_extras(self, state: State) -> dict:
        t = state["t"]
        extras = self._extras(state, torch.zeros(t.shape, dtype=torch.bool, device=t.device))
        zeros = torch.zeros((*t.shape, self.n_agents, 1), device=t.device)
        extras[keys.ENERGY] = zeros
        extras[keys.DISTANCE] = zeros.clone()
        extras[keys.BLOCKED] = torch.zeros_like(zeros, dtype=torch.bool)
        return extras

    # ------------------------------------------------------------ rendering
    def render(self, room: int = 0, width: int = 320, height: int = 240) -> np.ndarray:
        """RGB ``uint8`` frame ``(height, width, 3)`` of room ``room`` (TinyRenderer, headless)."""
        if self._client is None:
            raise RuntimeError("the world is built on the first reset; reset before rendering")
        if not 0 <= room < self._n_rooms:
            raise IndexError(f"room must be in [0, {self._n_rooms}), got {room}")
        c = self._client
        hx, hy = self.layout.half_size
        ox, oy = self._origin[room]
        view = c.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[ox, oy - 0.1 * hy, 0.0],
            distance=1.25 * max(hx / (width / height), hy) + 0.9,
            yaw=0,
            pitch=-62,
            roll=0,
            upAxisIndex=2,
        )
        proj = c.computeProjectionMatrixFOV(fov=50, aspect=width / height, nearVal=0.05, farVal=30.0)
        _, _, rgba, _, _ = c.getCameraImage(
            width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER, shadow=0
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()

    def close(self) -> None:
        """Disconnect the pybullet client (a later reset reconnects)."""
        if self._client is not None:
            self._client.disconnect()
            self._client = None
            self._n_rooms = 0

    @property
    def optimum(self) -> float:
        """Global optimum of the collective extrinsic return (docs/SCIENCE.md §1.3)."""
        return rules.escape_room_optimum(self.n_agents, self.min_at_lever)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class BulletEscapeRoomEnv(SocialDilemmaEnv):
    """Batched ER(N, M) with pybullet robots, as a TorchRL environment (module docstring).

    Same interface, keys and specs as :class:`~pimbot_rl.envs.EscapeRoomEnv`, plus the
    extras ``("agents", "energy" | "distance" | "blocked")``. ``batch_size=[*B]`` rooms are
    simulated side by side in one private pybullet client (DIRECT mode).

    Args:
        n_agents: N, at least 2.
        min_at_lever: M, with ``1 <= M < N``.
        max_steps: episode limit T (default 5).
        randomize: start every robot in a uniformly random zone.
        batch_size: any batch shape; ``prod(batch_size)`` rooms are simulated.
        device: torch device of the tensordicts (the physics runs on the CPU).

    Keyword Args:
        validate_inputs: check shape, dtype and range of actions and incentives.
        **physics: options of :class:`BulletEscapeRoomCore` (``layout``, ``time_step``,
            ``max_speed``, ``max_drive_time``, ...).

    Examples:
        >>> import torch
        >>> from pimbot_rl.envs import BulletEscapeRoomEnv
        >>> env = BulletEscapeRoomEnv(2, 1, batch_size=(2,))
        >>> td = env.reset()
        >>> td["agents", "action"] = torch.tensor([[0, 2], [1, 1]])
        >>> td = env.step(td)
        >>> td["next", "agents", "reward"].squeeze(-1).tolist()
        [[-1.0, 10.0], [0.0, 0.0]]
        >>> bool(td["next", "agents", "energy"][0].min() > 0), env.render().shape
        (True, (240, 320, 3))
    """

    core: BulletEscapeRoomCore

    def __init__(
        self,
        n_agents: int,
        min_at_lever: int,
        max_steps: int = 5,
        randomize: bool = False,
        batch_size: Sequence[int] | torch.Size | int = (),
        device: torch.device | str = "cpu",
        *,
        validate_inputs: bool = True,
        **physics: Any,
    ) -> None:
        core = BulletEscapeRoomCore(n_agents, min_at_lever, max_steps, randomize, **physics)
        super().__init__(core, batch_size=batch_size, device=device, validate_inputs=validate_inputs)
        self.min_at_lever = min_at_lever
        self.randomize = core.randomize

    def render(self, room: int = 0, width: int = 320, height: int = 240) -> np.ndarray:
        """RGB ``uint8`` frame ``(height, width, 3)`` of room ``room`` (flat index)."""
        return self.core.render(room, width, height)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.core.close()
        super().close(raise_if_closed=raise_if_closed)

    @property
    def optimum(self) -> float:
        """Global optimum of the collective extrinsic return of this room."""
        return self.core.optimum

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n_agents={self.n_agents}, min_at_lever={self.min_at_lever}, "
            f"max_steps={self.max_steps}, randomize={self.randomize}, "
            f"layout={self.core.layout_name!r}, batch_size={tuple(self.batch_size)})"
        )


def record_episode(
    env: EnvBase,
    policy_or_actions: Callable[[TensorDictBase], TensorDictBase] | Sequence[Any],
    path: str | Path,
    *,
    room: int = 0,
    fps: int = 10,
    frame_every: int = 3,
    width: int = 320,
    height: int = 240,
) -> Path:
    """Roll out one episode and write the frames of room ``room`` to a GIF or MP4.

    Args:
        env: a :class:`BulletEscapeRoomEnv`, or a ``TransformedEnv`` around one (it is
            reset first; actions go through its transforms).
        policy_or_actions: a TorchRL policy (a callable writing ``("agents", "action")``
            into the tensordict it gets) or a sequence of joint actions, each broadcastable
            to ``[*B, N]``. The episode ends when room ``room`` is done or the actions run out.
        path: ``*.gif``, or ``*.mp4`` when an imageio ffmpeg backend is installed (otherwise
            a GIF is written next to it, with a warning).

    Keyword Args:
        room: flat index of the room to film.
        fps: frames per second of the file.
        frame_every: one frame every this many control ticks while the robots drive.
        width: frame width in pixels.
        height: frame height in pixels.

    Returns:
        The path written.

    Examples:
        >>> import tempfile, pathlib
        >>> env = BulletEscapeRoomEnv(2, 1)
        >>> out = record_episode(env, [[0, 2]], pathlib.Path(tempfile.mkdtemp()) / "ep.gif")
        >>> out.suffix, out.stat().st_size > 0
        ('.gif', True)
    """
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"path must end in .gif or .mp4, got {path.name!r}")
    if path.suffix.lower() == ".mp4" and not _has_ffmpeg():
        warnings.warn("no imageio ffmpeg backend installed; writing a GIF instead", stacklevel=2)
        path = path.with_suffix(".gif")
    base = getattr(env, "base_env", env)
    if not isinstance(base, BulletEscapeRoomEnv):
        raise TypeError(f"record_episode needs a BulletEscapeRoomEnv, got {type(base).__name__}")
    core = base.core
    frames: list[np.ndarray] = []
    grab = functools.partial(core.render, room, width, height)
    td = env.reset()
    frames.append(grab())
    actions = None if callable(policy_or_actions) else list(policy_or_actions)
    n_steps = base.max_steps if actions is None else min(base.max_steps, len(actions))
    old_hook, old_every = core.frame_hook, core.frame_every
    core.frame_hook, core.frame_every = (lambda: frames.append(grab())), frame_every
    try:
        for k in range(n_steps):
            if actions is None:
                td = policy_or_actions(td)
            else:
                act = torch.as_tensor(actions[k], dtype=torch.int64, device=env.device)
                td.set(keys.ACTION, act.expand(*env.batch_size, base.n_agents).clone())
            td = env.step(td)
            frames.append(grab())
            done = td.get(("next", keys.DONE)).reshape(-1)
            if bool(done[room]):
                break
            td = step_mdp(td)
    finally:
        core.frame_hook, core.frame_every = old_hook, old_every
    frames.extend([frames[-1]] * max(1, fps // 2))  # hold the last frame a moment
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return path


def _has_ffmpeg() -> bool:
    return importlib.util.find_spec("imageio_ffmpeg") is not None or (
        importlib.util.find_spec("av") is not None
    )
