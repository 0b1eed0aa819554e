"""The robots in the plane: the robot room's physics without Bullet's multibody (``physics="planar"``).

:class:`PlanarWorld` is a :class:`~.world.BulletWorld` whose robots move in a planar model
computed here, in plain Python floats, instead of in Bullet. The rooms, the robots' geometry
and masses (read from ``assets/diffbot.urdf``), the controller (:mod:`.controller`, the same
code), the rules and the zone rule are those of the Bullet room; Bullet's client is still
built, and only used to draw the frames of :meth:`PlanarWorld.render`.

The model, per physics step ``dt``
    *Motors.* Each wheel's velocity motor reaches its target velocity in one step if the
    impulse that needs is within ``wheel_torque * dt``, as Bullet's velocity motor does: the
    impulses ``p = M (target - omega)`` are clipped to that bound, and the wheel velocities
    change by ``M^-1 p``. ``M`` is the robot's mass matrix in wheel coordinates for rolling
    without slipping,
    ``M = [[a, c], [c, a]]``, ``a = m r^2 / 4 + I_z r^2 / b^2 + J``, ``c = m r^2 / 4 - I_z r^2 / b^2``
    (mass ``m``, yaw inertia ``I_z`` and wheel spin inertia ``J`` from the URDF, :func:`robot_spec`; wheel radius
    ``r``, track ``b``). A wheel's torque is ``p / dt``, so ``energy`` is the same sum
    ``|torque * velocity| * dt`` as in Bullet.

    *Kinematics.* The base moves at ``v = r (omega_l + omega_r) / 2`` and turns at
    ``w = r (omega_r - omega_l) / b`` (wheels that do not slip, casters without friction),
    integrated along the heading at mid-step.

    *Contacts.* Chassis are discs of the chassis radius. Two discs that overlap are pushed
    apart along the line of their centres, the robot of the higher index by three quarters of
    the overlap and the other by a quarter (equal shares deadlock mirror-symmetric crossings;
    a sleeping robot that is hit wakes up), and a disc that crosses a wall is put back against
    it. Contacts move
    positions only: a robot pushing an obstacle keeps its wheel velocities (they slip), and
    the work it does on the obstacle is not counted.

    A sleeping robot is not integrated (until it is hit), and a frozen room is skipped
    entirely, as in Bullet. Parked robots do not drift, so their poses are exact.

What it leaves out
    Wheel slip under traction limits, the chassis' friction on walls and robots, the pushed
    robot's resistance (its braked wheels), tipping, and the solver's compliance. In the lanes
    layout, where robots never touch, none of this matters; in the triangle layout the outcome
    of a collision can differ from Bullet's. ``benchmarks/bench_bullet.py --accuracy`` measures
    the differences against ``v0`` (docs/results/ROBOTS.md).

Examples:
    >>> from pimbot_rl.envs.bullet import BulletEscapeRoomCore
    >>> import torch
    >>> core = BulletEscapeRoomCore(2, 1, physics="planar")
    >>> s = core.reset(None, None, torch.device("cpu"), None, torch.Size([2]))
    >>> s, out = core.step(s, torch.tensor([[0, 2], [1, 1]]), torch.zeros(2, 2, 2))
    >>> s["position"].tolist(), out.reward.tolist()
    ([[0, 2], [1, 1]], [[-1.0, 10.0], [0.0, 0.0]])
"""

from __future__ import annotations

import functools
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from pimbot_rl.envs import rules
from pimbot_rl.envs.bullet.layout import (
    ROBOT_RADIUS,
    SPAWN_HEIGHT,
    WHEEL_RADIUS,
    WHEEL_TRACK,
    robot_urdf_path,
)
from pimbot_rl.envs.bullet.world import BulletWorld

#: the share of the overlap of two chassis by which the robot of the higher index is pushed (the
#: other takes the rest): with equal shares, two robots of a mirror-symmetric crossing (the
#: triangle layout's start) press against each other side by side until they stall, where
#: Bullet's sequential solver breaks the symmetry and one passes first
_YIELD = 0.75
#: what the planar model reports in place of a joint's reaction forces (nobody reads them)
_NO_FORCES = (0.0,) * 6


@dataclass(frozen=True)
class RobotSpec:
    """What the planar model needs of the robot URDF, about the wheel axle's centre.

    Attributes:
        mass: total mass (kg).
        yaw_inertia: moment of inertia about the vertical axis (kg m^2).
        wheel_inertia: one wheel's moment of inertia about its axle (kg m^2).
        wheel_speed_limit: the wheel joints' velocity limit (rad/s).
        wheel_joints: joint indices ``[left, right]`` of the wheels (Bullet's numbering: the
            URDF's joints in order).
    """

    mass: float
    yaw_inertia: float
    wheel_inertia: float
    wheel_speed_limit: float
    wheel_joints: tuple[int, ...]

    def wheel_mass_matrix(self) -> tuple[float, float]:
        """``(a, c)`` of the mass matrix ``[[a, c], [c, a]]`` in wheel velocities (module docstring)."""
        trans = self.mass * WHEEL_RADIUS**2 / 4
        turn = self.yaw_inertia * WHEEL_RADIUS**2 / WHEEL_TRACK**2
        return trans + turn + self.wheel_inertia, trans - turn


def _rotation(rpy: list[float]) -> np.ndarray:
    """URDF ``rpy`` (fixed axes x, y, z) as a rotation matrix."""
    (cr, cp, cy), (sr, sp, sy) = np.cos(rpy), np.sin(rpy)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _origin(element: ET.Element | None) -> tuple[np.ndarray, np.ndarray]:
    if element is None or element.find("origin") is None:
        return np.zeros(3), np.eye(3)
    origin = element.find("origin")
    xyz = [float(v) for v in origin.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in origin.get("rpy", "0 0 0").split()]
    return np.array(xyz), _rotation(rpy)


@functools.cache
def robot_spec() -> RobotSpec:
    """The mass properties and wheels of ``assets/diffbot.urdf`` (every link jointed to the base).

    The yaw inertia adds up every link's inertia tensor turned into the base frame, about the
    vertical axis through the base origin (the wheel axle's centre), with its offset
    (parallel axes). The wheel inertia is a wheel link's inertia about its joint axis.
    """
    robot = ET.parse(robot_urdf_path()).getroot()
    joints = list(robot.iter("joint"))
    joint_of = {j.find("child").get("link"): j for j in joints}
    mass = yaw = 0.0
    wheel = None
    for link in robot.iter("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue
        m = float(inertial.find("mass").get("value"))
        i = inertial.find("inertia")
        xx, xy, xz, yy, yz, zz = (float(i.get(name)) for name in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"))
        tensor = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        com, com_rot = _origin(inertial)
        joint = joint_of.get(link.get("name"))
        at, rot = _origin(joint)
        centre = at + rot @ com
        turned = (rot @ com_rot) @ tensor @ (rot @ com_rot).T
        mass += m
        yaw += turned[2, 2] + m * (centre[0] ** 2 + centre[1] ** 2)
        if joint is not None and joint.get("type") in ("continuous", "revolute"):
            axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
            wheel = float(axis @ com_rot @ tensor @ com_rot.T @ axis)
    wheels = [k for k, j in enumerate(joints) if j.get("type") in ("continuous", "revolute")]
    if wheel is None or len(wheels) != 2:
        raise RuntimeError("the robot URDF does not have two wheel joints")
    limit = float(joints[wheels[0]].find("limit").get("velocity"))
    return RobotSpec(float(mass), float(yaw), wheel, limit, tuple(wheels))


class PlanarWorld(BulletWorld):
    """:class:`~.world.BulletWorld` whose robots the planar model moves (module docstring).

    Same constructor, attributes and methods; the hot-path functions the controller binds
    (``get_pose``, ``get_joints``, ``set_motors``, ``step_simulation``) are this model's, and
    Bullet's client holds the robots only for :meth:`render`, which first puts them where the
    model has them.

    Examples:
        >>> import numpy as np
        >>> from pimbot_rl.envs.bullet.layout import RoomLayout
        >>> world = PlanarWorld(2, RoomLayout.make("lanes", 2, 0.6, 0.3), time_step=1 / 12,
        ...                     solver_iterations=10, wheel_torque=0.3)
        >>> world.build(1)
        >>> world.set_motors(world.robot_ids[0], world.wheels, 0, targetVelocities=[5.0, 5.0],
        ...                  forces=[0.3, 0.3])
        >>> world.wake(world.robot_ids[0])
        >>> world.step_simulation()
        >>> xy, yaw = world.read_poses()
        >>> round(float(xy[0, 0] - world.layout.slot[1, 0, 0]), 4)  # 5 rad/s x 0.033 m x 1/12 s
        0.0138
        >>> world.close()
    """

    #: the model's state exists (Bullet's rooms are made only for :meth:`render`)
    _modelled = False

    @property
    def built(self) -> bool:
        """Whether the rooms exist (:meth:`build` was called, :meth:`close` was not since)."""
        return self._modelled and self.n_rooms > 0

    def build(self, n_rooms: int) -> None:
        """(Re)build the model's ``n_rooms`` rooms, every robot asleep at its start slot.

        Bullet's rooms (walls, robots, visuals) are made on the first :meth:`render` only.
        """
        n, spec = self.n_agents, robot_spec()
        self.n_rooms = n_rooms
        self.origin = self.room_origins(n_rooms)
        self.robot_ids = list(range(n_rooms * n))
        self.wheels = list(spec.wheel_joints)
        self.max_wheel_speed = spec.wheel_speed_limit
        self.frozen = np.zeros(n_rooms, dtype=bool)
        self._door_bodies: list[int] = []
        self._door_shown = np.zeros(n_rooms, dtype=bool)
        self._door_open = np.zeros(n_rooms, dtype=bool)
        self._drawn: list[int] | None = None  # Bullet's body of every robot, once drawn
        self._k = {body: k for k, body in enumerate(self.robot_ids)}
        count = n_rooms * n  # per robot: pose, and per wheel: velocity, angle, torque, command
        self._x, self._y, self._yaw = [0.0] * count, [0.0] * count, [0.0] * count
        self._omega, self._angle, self._torque, self._target, self._force = (
            [[0.0, 0.0] for _ in range(count)] for _ in range(5)
        )
        self._awake = [False] * count
        self._synced = [False] * n_rooms  # Bullet's robots of the room are where the model has them
        a, c = spec.wheel_mass_matrix()
        self._mass = (a, c, a * a - c * c)
        self.get_pose = self._get_pose
        self.get_joints = self._get_joints
        self.set_motors = self._set_motors
        self.step_simulation = self._step
        self._modelled = True
        self.place(np.arange(n_rooms), np.full((n_rooms, n), rules.START))

    # ------------------------------------------------------------ the model's API
    def _get_pose(self, body: int) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        k = self._k[body]
        half = self._yaw[k] / 2
        return (self._x[k], self._y[k], SPAWN_HEIGHT), (0.0, 0.0, math.sin(half), math.cos(half))

    def _get_joints(self, body: int, joints: list[int]) -> tuple[tuple, ...]:
        # (joints: the wheels, in the order of self.wheels; pybullet's state tuple per joint)
        k = self._k[body]
        angle, omega, torque = self._angle[k], self._omega[k], self._torque[k]
        return tuple((angle[j], omega[j], _NO_FORCES, torque[j]) for j in range(len(joints)))

    def _set_motors(
        self,
        body: int,
        joints: list[int],
        control: int,
        targetVelocities: list[float],
        forces: list[float],
    ) -> None:
        k = self._k[body]
        self._target[k] = [float(v) for v in targetVelocities]
        self._force[k] = [float(f) for f in forces]

    def _step(self) -> None:
        """Advance every awake robot of every room that is not frozen by one time step."""
        dt, awake, n = self.time_step, self._awake, self.n_agents
        a, c, det = self._mass
        r, half_track = WHEEL_RADIUS, WHEEL_TRACK / 2
        xs, ys, yaws = self._x, self._y, self._yaw
        moved_rooms = set()
        for k in range(len(awake)):
            if not awake[k]:
                continue
            omega, target, force = self._omega[k], self._target[k], self._force[k]
            dl, dr = target[0] - omega[0], target[1] - omega[1]
            pl, pr = a * dl + c * dr, c * dl + a * dr
            bl, br = force[0] * dt, force[1] * dt
            if abs(pl) > bl or abs(pr) > br:  # the motors' impulse bound
                pl, pr = max(-bl, min(bl, pl)), max(-br, min(br, pr))
                dl, dr = (a * pl - c * pr) / det, (a * pr - c * pl) / det
            wl, wr = omega[0] + dl, omega[1] + dr
            self._omega[k] = [wl, wr]
            self._torque[k] = [pl / dt, pr / dt]
            angle = self._angle[k]
            self._angle[k] = [angle[0] + wl * dt, angle[1] + wr * dt]
            v = r * (wl + wr) / 2
            w = r * (wr - wl) / (2 * half_track)
            if v != 0.0 or w != 0.0:
                heading = yaws[k] + w * dt / 2
                xs[k] += v * dt * math.cos(heading)
                ys[k] += v * dt * math.sin(heading)
                yaws[k] = (yaws[k] + w * dt + math.pi) % (2 * math.pi) - math.pi
                moved_rooms.add(k // n)
        if moved_rooms:
            self._contacts(sorted(moved_rooms))

    def _contacts(self, rooms: list[int]) -> None:
        """Push overlapping chassis apart and robots back inside the walls, in ``rooms``."""
        n, xs, ys, awake = self.n_agents, self._x, self._y, self._awake
        touch = 2 * ROBOT_RADIUS
        hx, hy = (h - ROBOT_RADIUS for h in self.layout.half_size)
        for b in rooms:
            lo = b * n
            for i in range(lo, lo + n):
                for j in range(i + 1, lo + n):
                    dx, dy = xs[j] - xs[i], ys[j] - ys[i]
                    d2 = dx * dx + dy * dy
                    if d2 >= touch * touch:
                        continue
                    d = math.sqrt(d2)
                    if d == 0.0:
                        dx, dy, d = 1.0, 0.0, 1.0
                    push = (touch - d) / d
                    xs[i] -= dx * push * (1 - _YIELD)
                    ys[i] -= dy * push * (1 - _YIELD)
                    xs[j] += dx * push * _YIELD
                    ys[j] += dy * push * _YIELD
                    awake[i] = awake[j] = True  # a sleeping robot that is hit wakes up
            ox, oy = self.origin[b]
            for k in range(lo, lo + n):
                xs[k] = ox + max(-hx, min(hx, xs[k] - ox))
                ys[k] = oy + max(-hy, min(hy, ys[k] - oy))
            self._synced[b] = False

    # ------------------------------------------------------------ BulletWorld's robots
    def place(self, rooms: np.ndarray, zones: np.ndarray) -> None:
        """Put the robots of ``rooms`` (``[K]``) at rest at their slots of ``zones`` (``[K, N]``), asleep."""
        lay, n = self.layout, self.n_agents
        for b, zs in zip(rooms.tolist(), zones.tolist()):
            for i, z in enumerate(zs):
                k = b * n + i
                x, y = self.origin[b] + lay.slot[z, i]
                self._x[k], self._y[k], self._yaw[k] = float(x), float(y), float(lay.spawn_yaw)
                self._omega[k], self._angle[k], self._torque[k] = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
                self._target[k] = [0.0, 0.0]
                self._force[k] = [self.wheel_torque] * 2
                self._awake[k] = False
            self._synced[b] = False

    def sleep(self, body: int) -> None:
        """Park robot ``body``: its wheels stop, and it is not integrated until it is hit or woken."""
        k = self._k[body]
        self._omega[k] = [0.0, 0.0]
        self._awake[k] = False

    def wake(self, body: int) -> None:
        """Let the model move robot ``body`` again."""
        self._awake[self._k[body]] = True

    def freeze(self, rooms: np.ndarray) -> None:
        """Take the robots of ``rooms`` (``[K]``), which must all be asleep, out of the model."""
        for b in np.asarray(rooms).tolist():
            for k in range(b * self.n_agents, (b + 1) * self.n_agents):
                self._awake[k] = False
        self.frozen[rooms] = True

    def thaw(self, rooms: np.ndarray) -> None:
        """Put the robots of the frozen ``rooms`` (``[K]``) back, asleep."""
        self.frozen[rooms] = False

    def read_poses(self, bodies: list[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World ``xy`` ``[R, 2]`` and ``yaw`` ``[R]`` of ``bodies`` (default: every robot), from the model."""
        ks = range(len(self._x)) if bodies is None else [self._k[b] for b in bodies]
        xy = np.array([[self._x[k], self._y[k]] for k in ks], dtype=float).reshape(-1, 2)
        return xy, np.array([self._yaw[k] for k in ks], dtype=float)

    def _draw(self) -> None:
        """Make Bullet's rooms (once per :meth:`build`): walls, visuals and a robot body per robot."""
        if not self.built:
            raise RuntimeError("the world is built on the first reset; reset before rendering")
        if self._drawn is not None:
            return
        model = (self.robot_ids, self.get_pose, self.get_joints, self.set_motors, self.step_simulation)
        door_open, frozen = self._door_open.copy(), self.frozen.copy()
        BulletWorld.build(self, self.n_rooms)  # (rebinds what the model keeps: put back below)
        self._drawn = self.robot_ids
        self.robot_ids, self.get_pose, self.get_joints, self.set_motors, self.step_simulation = model
        self.frozen = frozen
        self.show_door(np.arange(self.n_rooms), door_open)
        self._synced = [False] * self.n_rooms

    def camera(self, room: int, width: int, height: int, top_down: bool = False) -> tuple[list, list]:
        """The camera matrices of room ``room`` (:meth:`BulletWorld.camera`; Bullet's rooms made if need be)."""
        self._draw()
        return super().camera(room, width, height, top_down)

    def render(
        self, room: int = 0, width: int = 320, height: int = 240, top_down: bool = False
    ) -> np.ndarray:
        """RGB frame of room ``room`` (:meth:`BulletWorld.render`), Bullet's robots put where the model has them."""
        if self.built and not 0 <= room < self.n_rooms:
            raise IndexError(f"room must be in [0, {self.n_rooms}), got {room}")
        self._draw()
        if not self._synced[room]:
            c, n = self.client, self.n_agents
            for k in range(room * n, (room + 1) * n):
                body, half = self._drawn[k], self._yaw[k] / 2
                c.resetBasePositionAndOrientation(
                    body, [self._x[k], self._y[k], SPAWN_HEIGHT], [0.0, 0.0, math.sin(half), math.cos(half)]
                )
                for j, q in zip(self.wheels, self._angle[k]):
                    c.resetJointState(body, j, q, 0.0)
            self._synced[room] = True
        return super().render(room, width, height, top_down)

    def close(self) -> None:
        """Drop the model's rooms and disconnect Bullet's client if one was made (a later :meth:`build` remakes them)."""
        super().close()
        self._modelled = False
        self.n_rooms = 0
