"""The physical world of a batch of robot rooms: one private pybullet client, ``B`` rooms.

``B`` rooms live side by side in *one* pybullet client (``DIRECT`` mode, private, so several
worlds coexist in a process): a grid of walled rooms, each with its floor, its three coloured
zones, a door panel in the wall behind the door zone, and ``N`` robots
(``assets/diffbot.urdf``). :class:`BulletWorld` builds that world, teleports robots, reads
their poses, puts them to sleep and wakes them, colours the doors and renders a room. It
knows nothing of the game's rules (:mod:`.core`) or of how the robots drive
(:mod:`.controller`).

Physics
    A fixed number of solver iterations that always all run, deterministic overlapping pairs,
    and the time step of the core. A robot that is put to sleep is skipped by Bullet's
    integrator until a command or a collision wakes it. Bullet still computes the contacts of a
    sleeping robot with the floor and the walls (~6 us per robot and tick), so a room whose
    robots are all asleep can be *frozen* (:meth:`BulletWorld.freeze`: its robots stop taking
    part in collision detection) and costs nothing more until it is thawed.

Collision filter (``collision_filter``, the ``lite`` preset)
    By default every link of every robot (chassis, two wheels, two casters) is paired with the
    floor and with the room's walls. With the filter, the wheels and casters collide only with
    the floor and the chassis only with the walls and the other robots' chassis; with
    ``wheel_shape="sphere"`` the wheels' collision shapes are spheres of the wheel radius
    (which roll on the flat floor like the cylinders, and would stick out of the chassis
    sideways without the filter).

Visuals
    The floor tiles, zones and door panels have no collision shape, but every body costs the
    physics step ~0.35 us per tick; with ``eager_visuals=False`` they are created on the first
    :meth:`BulletWorld.render` only (the walls and robots always exist).
"""

from __future__ import annotations

import atexit
import functools
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pybullet
from pybullet_utils import bullet_client

from pimbot_rl.envs import rules
from pimbot_rl.envs.bullet.layout import (
    SPAWN_HEIGHT,
    WALL_THICKNESS,
    WHEEL_RADIUS,
    RoomLayout,
    robot_urdf_path,
)

_SLEEP_THRESHOLD = 0.1
_WALL_HEIGHT = 0.2
_ROOM_GAP = 0.3
_ZONE_COLOURS = ((0.85, 0.25, 0.2, 1.0), (0.55, 0.6, 0.7, 1.0), (0.2, 0.7, 0.3, 1.0))
_DOOR_CLOSED = (0.6, 0.15, 0.1, 1.0)
_DOOR_OPEN = (0.3, 0.95, 0.4, 1.0)
#: the wheels' collision shapes ``wheel_shape`` can give (the visuals stay cylinders)
WHEEL_SHAPES = ("cylinder", "sphere")
# collision groups of ``collision_filter``: wheels and casters touch only the floor, the
# chassis only the walls and the other robots' chassis
_CHASSIS, _WALLS, _FLOOR, _WHEELS = 1, 2, 4, 8


@functools.cache
def _sphere_wheel_urdf() -> Path:
    """The robot URDF with sphere collision shapes of the same radius for the two wheels.

    Written once per process into a new temporary directory (pybullet loads URDFs from files
    only); everything but the wheels' ``<collision>`` geometry is the shipped file's.
    """
    text = robot_urdf_path().read_text()
    wheel = '<collision>\n      <geometry><cylinder radius="0.033" length="0.018"/></geometry>'
    if text.count(wheel) != 2:
        raise RuntimeError("the robot URDF's wheel collision shapes are not the expected cylinders")
    text = text.replace(wheel, f'<collision>\n      <geometry><sphere radius="{WHEEL_RADIUS}"/></geometry>')
    folder = tempfile.mkdtemp(prefix="pimbot_rl-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)  # (pybullet has read it by then)
    path = Path(folder) / "diffbot_sphere_wheels.urdf"
    path.write_text(text)
    return path


class BulletWorld:
    """``n_rooms`` robot rooms of one layout in one private pybullet client (module docstring).

    Nothing is simulated until :meth:`build`; a later :meth:`build` rebuilds from scratch (for
    another number of rooms), and :meth:`close` disconnects. Robots are indexed flat,
    ``k = room * N + i``.

    Args:
        n_agents: robots per room.
        layout: where the zones and slots are.

    Keyword Args:
        time_step: physics time step (s).
        solver_iterations: constraint-solver iterations.
        wheel_torque: torque limit of the wheel motors (N m).
        eager_visuals: create the floor, zone and door bodies at :meth:`build` (``True``) or
            on the first :meth:`render` (``False``).
        collision_filter: wheels and casters collide only with the floor, the chassis only
            with the walls and the other robots (module docstring).
        wheel_shape: the wheels' collision shapes, ``"cylinder"`` (the URDF's) or
            ``"sphere"`` (needs ``collision_filter``).

    Attributes:
        client: the pybullet client, or ``None`` before :meth:`build` and after :meth:`close`.
        n_rooms: rooms currently built (0 if none).
        origin: ``[n_rooms, 2]`` world position of every room's centre.
        robot_ids: the ``n_rooms * N`` robot bodies, flat.
        wheels: joint indices ``[left, right]`` of a robot's wheels.
        max_wheel_speed: the URDF's wheel velocity limit (rad/s).
    """

    def __init__(
        self,
        n_agents: int,
        layout: RoomLayout,
        *,
        time_step: float,
        solver_iterations: int,
        wheel_torque: float,
        eager_visuals: bool = True,
        collision_filter: bool = False,
        wheel_shape: str = "cylinder",
    ) -> None:
        if wheel_shape not in WHEEL_SHAPES:
            raise ValueError(f"wheel_shape must be one of {list(WHEEL_SHAPES)}, got {wheel_shape!r}")
        if wheel_shape != "cylinder" and not collision_filter:
            # a sphere wheel sticks out of the chassis sideways: it may only touch the floor
            raise ValueError("wheel_shape='sphere' needs collision_filter=True")
        self.collision_filter = collision_filter
        self.wheel_shape = wheel_shape
        self.n_agents = n_agents
        self.layout = layout
        self.time_step = time_step
        self.solver_iterations = solver_iterations
        self.wheel_torque = wheel_torque
        self.eager_visuals = eager_visuals
        self.client: bullet_client.BulletClient | None = None
        self.n_rooms = 0

    # ------------------------------------------------------------------ build
    def build(self, n_rooms: int) -> None:
        """(Re)build the world for ``n_rooms`` rooms, every robot at its start slot."""
        if self.client is None:
            self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        c = self.client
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
        self.get_pose = c.getBasePositionAndOrientation
        self.get_joints = c.getJointStates
        self.set_motors = c.setJointMotorControlArray
        self.step_simulation = c.stepSimulation
        self._change_dynamics = c.changeDynamics

        n, lay = self.n_agents, self.layout
        hx, hy = lay.half_size
        self.origin = self.room_origins(n_rooms)

        floor = c.createCollisionShape(pybullet.GEOM_PLANE)
        floor_body = c.createMultiBody(0, floor, -1, [0, 0, 0])
        t, h = WALL_THICKNESS, _WALL_HEIGHT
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
        self.n_rooms = n_rooms
        self._door_bodies: list[int] = []
        self._door_shown = np.zeros(n_rooms, dtype=bool)
        self._door_open = np.zeros(n_rooms, dtype=bool)
        visuals = self._visual_shapes() if self.eager_visuals else None
        walls = []
        for b in range(n_rooms):
            walls.append(c.createMultiBody(0, wall_col, wall_vis, [*self.origin[b], 0]))
            if visuals is not None:  # (v0's order of the bodies: a room's walls, then its visuals)
                self._room_visuals(b, visuals)

        urdf = str(robot_urdf_path() if self.wheel_shape == "cylinder" else _sphere_wheel_urdf())
        # Load every robot at its own start slot: robots loaded on top of each other would
        # leave contact manifolds behind that perturb the first steps after the teleport.
        orn = pybullet.getQuaternionFromEuler([0, 0, lay.spawn_yaw])
        self.robot_ids = [
            int(
                c.loadURDF(
                    urdf,
                    [*(self.origin[b] + lay.slot[rules.START, i]), WHEEL_RADIUS],
                    orn,
                    flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                )
            )
            for b in range(n_rooms)
            for i in range(n)
        ]
        wheels = [
            j
            for j in range(c.getNumJoints(self.robot_ids[0]))
            if c.getJointInfo(self.robot_ids[0], j)[2] == pybullet.JOINT_REVOLUTE
        ]
        self.wheels = wheels  # [left, right]
        # The URDF's velocity limit (rad/s); commands are scaled to stay below it.
        self.max_wheel_speed = float(c.getJointInfo(self.robot_ids[0], wheels[0])[11])
        for body in self.robot_ids:
            # pybullet starts every joint with a velocity motor; make it ours.
            self.set_motors(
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
        # (link, group, mask) of a robot's colliders when it takes part in the simulation:
        # Bullet's defaults for a dynamic body (group 1, colliding with everything), or the
        # filter's groups.
        links = range(-1, c.getNumJoints(self.robot_ids[0]))
        if self.collision_filter:
            self._link_filters = [
                (link, *((_CHASSIS, _CHASSIS | _WALLS) if link == -1 else (_WHEELS, _FLOOR)))
                for link in links
            ]
            c.setCollisionFilterGroupMask(floor_body, -1, _FLOOR, _WHEELS)
            for body in walls:
                c.setCollisionFilterGroupMask(body, -1, _WALLS, _CHASSIS)
            self._set_collisions(np.arange(n_rooms), None)
        else:
            self._link_filters = [(link, 1, -1) for link in links]
        self.frozen = np.zeros(n_rooms, dtype=bool)

    @property
    def built(self) -> bool:
        """Whether the rooms exist (:meth:`build` was called, :meth:`close` was not since)."""
        return self.client is not None and self.n_rooms > 0

    def room_origins(self, n_rooms: int) -> np.ndarray:
        """``[n_rooms, 2]`` world position of every room's centre: a square grid, walls apart by a gap."""
        hx, hy = self.layout.half_size
        n_cols = math.ceil(math.sqrt(n_rooms))
        pitch = np.array([2 * hx + 2 * WALL_THICKNESS + _ROOM_GAP, 2 * hy + 2 * WALL_THICKNESS + _ROOM_GAP])
        idx = np.arange(n_rooms)
        return np.stack([idx % n_cols, idx // n_cols], -1) * pitch

    def _visual_shapes(self) -> tuple[int, list[int], int]:
        """The floor tile's, the zones' and the door panel's visual shapes (no collision)."""
        c, lay = self.client, self.layout
        hx, hy = lay.half_size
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
            pybullet.GEOM_BOX, halfExtents=[*lay.door_half, _WALL_HEIGHT / 2 + 0.01], rgbaColor=_DOOR_CLOSED
        )
        return floor_vis, zone_vis, door_vis

    def _room_visuals(self, b: int, shapes: tuple[int, list[int], int]) -> None:
        c, lay, (floor_vis, zone_vis, door_vis) = self.client, self.layout, shapes
        ox, oy = self.origin[b]
        c.createMultiBody(0, -1, floor_vis, [ox, oy, 0.001])
        for z in range(3):
            cx, cy = lay.zone_centre[z]
            c.createMultiBody(0, -1, zone_vis[z], [ox + cx, oy + cy, 0.003])
        px, py = lay.door_centre
        self._door_bodies.append(c.createMultiBody(0, -1, door_vis, [ox + px, oy + py, _WALL_HEIGHT / 2]))

    def _build_visuals(self) -> None:
        """Create every room's floor tile, zones and door panel (lazily, for rendering)."""
        shapes = self._visual_shapes()
        for b in range(self.n_rooms):
            self._room_visuals(b, shapes)
        self._door_shown[:] = False
        self.show_door(np.arange(self.n_rooms), self._door_open.copy())

    # ----------------------------------------------------------------- robots
    def place(self, rooms: np.ndarray, zones: np.ndarray) -> None:
        """Teleport the robots of ``rooms`` (``[K]``) to their slots of ``zones`` (``[K, N]``)."""
        c, lay, n = self.client, self.layout, self.n_agents
        orn = pybullet.getQuaternionFromEuler([0, 0, lay.spawn_yaw])
        for b, zs in zip(rooms.tolist(), zones.tolist()):
            for i, z in enumerate(zs):
                body = self.robot_ids[b * n + i]
                x, y = self.origin[b] + lay.slot[z, i]
                c.resetBasePositionAndOrientation(body, [x, y, SPAWN_HEIGHT], orn)
                c.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0])
                for j in self.wheels:
                    c.resetJointState(body, j, 0.0, 0.0)
                self.set_motors(
                    body,
                    self.wheels,
                    pybullet.VELOCITY_CONTROL,
                    targetVelocities=[0.0, 0.0],
                    forces=[self.wheel_torque] * 2,
                )
                self.sleep(body)

    def sleep(self, body: int) -> None:
        """Park robot ``body``: Bullet stops simulating it until it is hit or woken."""
        # Bullet keeps a body asleep only while it is (nearly) still, so the residual velocity
        # of the braking robot (a few mm/s after ``settle_time``) is removed first.
        c = self.client
        c.resetBaseVelocity(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        for j, (q, *_) in zip(self.wheels, self.get_joints(body, self.wheels)):
            c.resetJointState(body, j, q, 0.0)
        self._change_dynamics(body, -1, activationState=pybullet.ACTIVATION_STATE_SLEEP)

    def wake(self, body: int) -> None:
        """Let Bullet simulate robot ``body`` again."""
        self._change_dynamics(body, -1, activationState=pybullet.ACTIVATION_STATE_WAKE_UP)

    def freeze(self, rooms: np.ndarray) -> None:
        """Take the robots of ``rooms`` (``[K]``), which must all be asleep, out of the simulation.

        A frozen room costs the physics step (almost) nothing: its robots leave collision
        detection and cannot wake up, so they stay exactly where they are (without collisions
        nothing would hold them up, but nothing integrates a sleeping body), and nothing of
        another room can reach them. :meth:`thaw` puts them back before any of them drives.
        """
        rooms = rooms[~self.frozen[rooms]]
        if not len(rooms):
            return
        state = pybullet.ACTIVATION_STATE_SLEEP | pybullet.ACTIVATION_STATE_DISABLE_WAKEUP
        for b in rooms.tolist():
            for body in self.robot_ids[b * self.n_agents : (b + 1) * self.n_agents]:
                self._change_dynamics(body, -1, activationState=state)
        self._set_collisions(rooms, 0)
        self.frozen[rooms] = True

    def thaw(self, rooms: np.ndarray) -> None:
        """Put the robots of the frozen ``rooms`` (``[K]``) back into the simulation, asleep."""
        rooms = rooms[self.frozen[rooms]]
        if not len(rooms):
            return
        self._set_collisions(rooms, None)
        # (re-added colliders would wake their body: it goes back to sleep until it drives)
        state = pybullet.ACTIVATION_STATE_ENABLE_WAKEUP | pybullet.ACTIVATION_STATE_SLEEP
        for b in rooms.tolist():
            for body in self.robot_ids[b * self.n_agents : (b + 1) * self.n_agents]:
                self._change_dynamics(body, -1, activationState=state)
        self.frozen[rooms] = False

    def _set_collisions(self, rooms: np.ndarray, off: int | None) -> None:
        """Give the robots of ``rooms`` their links' own groups and masks (``off=None``), or group and mask ``off``."""
        n, set_mask = self.n_agents, self.client.setCollisionFilterGroupMask
        for b in rooms.tolist():
            for body in self.robot_ids[b * n : (b + 1) * n]:
                for link, group, mask in self._link_filters:
                    if off is None:
                        set_mask(body, link, group, mask)
                    else:
                        set_mask(body, link, off, off)

    def read_poses(self, bodies: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World ``xy`` ``[R, 2]`` and ``yaw`` ``[R]`` of ``bodies`` (default: every robot, R = rooms x N)."""
        raw = np.array([p + q for p, q in map(self.get_pose, self.robot_ids if bodies is None else bodies)])
        # Yaw of a robot that stays upright (|roll|, |pitch| < 0.02 rad): the heading error
        # of ignoring the tilt is second order in it.
        return raw[:, :2], 2 * np.arctan2(raw[:, 5], raw[:, 6])

    def local_poses(self) -> np.ndarray:
        """``[n_rooms, N, 3]`` room-local ``(x, y, yaw)`` of every robot."""
        xy, yaw = self.read_poses()
        local = xy - np.repeat(self.origin, self.n_agents, 0)
        return np.concatenate([local, yaw[:, None]], -1).reshape(self.n_rooms, self.n_agents, 3)

    # ------------------------------------------------------------- rendering
    def show_door(self, rooms: np.ndarray, is_open: np.ndarray) -> None:
        """Colour the door panels of ``rooms`` (``[K]``) open or closed (``[K]`` bool)."""
        self._door_open[rooms] = is_open
        if not self._door_bodies:  # no visuals yet: render() colours them when it makes them
            return
        changed = self._door_shown[rooms] != is_open
        for b, now_open in zip(rooms[changed].tolist(), is_open[changed].tolist()):
            colour = _DOOR_OPEN if now_open else _DOOR_CLOSED
            self.client.changeVisualShape(self._door_bodies[b], -1, rgbaColor=colour)
            self._door_shown[b] = now_open

    def camera(self, room: int, width: int, height: int, top_down: bool = False) -> tuple[list, list]:
        """The ``(view, projection)`` matrices (pybullet's) of the camera that films room ``room``.

        ``top_down``: straight down from above the room's centre, the whole room (walls and
        door) in the frame, +y up; otherwise an oblique view from the start side.
        """
        c = self.client
        hx, hy = self.layout.half_size
        ox, oy = self.origin[room]
        aspect = width / height
        if top_down:
            fov = 40.0
            margin = 2 * WALL_THICKNESS + 0.05
            height_m = max(hy + margin, (hx + margin) / aspect) / math.tan(math.radians(fov / 2))
            view = c.computeViewMatrix([ox, oy, height_m], [ox, oy, 0.0], [0.0, 1.0, 0.0])
        else:
            fov = 50.0
            view = c.computeViewMatrixFromYawPitchRoll(
                cameraTargetPosition=[ox, oy - 0.1 * hy, 0.0],
                distance=1.25 * max(hx / aspect, hy) + 0.9,
                yaw=0,
                pitch=-62,
                roll=0,
                upAxisIndex=2,
            )
        proj = c.computeProjectionMatrixFOV(fov=fov, aspect=aspect, nearVal=0.05, farVal=30.0)
        return view, proj

    def render(
        self, room: int = 0, width: int = 320, height: int = 240, top_down: bool = False
    ) -> np.ndarray:
        """RGB ``uint8`` frame ``(height, width, 3)`` of room ``room`` (TinyRenderer, headless)."""
        if self.client is None:
            raise RuntimeError("the world is built on the first reset; reset before rendering")
        if not 0 <= room < self.n_rooms:
            raise IndexError(f"room must be in [0, {self.n_rooms}), got {room}")
        if not self._door_bodies:
            self._build_visuals()
        view, proj = self.camera(room, width, height, top_down)
        _, _, rgba, _, _ = self.client.getCameraImage(
            width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER, shadow=0
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()

    def pixels(
        self, room: int, local: np.ndarray, width: int, height: int, top_down: bool = False, z: float = 0.0
    ) -> np.ndarray:
        """Pixel ``(column, row)`` ``[..., 2]`` of room-local points ``local`` ``[..., 2]``.

        The points are at height ``z``, and the pixels those of the frame :meth:`render` makes
        with the same arguments.
        """
        view, proj = self.camera(room, width, height, top_down)
        # pybullet's matrices are column-major
        m = np.asarray(proj, dtype=float).reshape(4, 4).T @ np.asarray(view, dtype=float).reshape(4, 4).T
        pts = np.asarray(local, dtype=float) + self.origin[room]
        hom = np.concatenate([pts, np.full((*pts.shape[:-1], 1), z), np.ones((*pts.shape[:-1], 1))], -1)
        clip = hom @ m.T
        ndc = clip[..., :2] / clip[..., 3:4]
        return np.stack([(ndc[..., 0] + 1) / 2 * width, (1 - ndc[..., 1]) / 2 * height], -1)

    def close(self) -> None:
        """Disconnect the pybullet client (a later :meth:`build` reconnects)."""
        if self.client is not None:
            self.client.disconnect()
            self.client = None
            self.n_rooms = 0
