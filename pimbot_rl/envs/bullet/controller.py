"""How the robots drive during one env step: a closed-loop go-to-goal controller for a batch of rooms.

One env step
    Every robot of every room drives to *its own slot* in its target zone (slot ``i`` of
    a zone belongs to robot ``i``, so robots that pick the same zone never aim at the same
    point) with a closed-loop go-to-goal controller, run at every control tick
    (``control_substeps`` physics steps): it drives
    forwards or backwards (whichever needs the smaller turn), steers with a proportional
    heading law, turns on the spot while its heading error exceeds ``turn_in_place``,
    brakes along ``v <= sqrt(2 a d)`` and stops within ``arrive_tolerance`` of its slot (or
    when it drives past the slot closer than three times that). A robot that has stopped
    for ``settle_time`` is *parked*: put to sleep, so Bullet no longer simulates it until
    another robot hits it. A room's step ends when every robot of it is parked or stalled (no
    progress for ``stall_time``), or after ``max_drive_time`` of simulated time; with
    ``stop_idle_rooms`` the room is then frozen while the other rooms of the batch drive on
    (v0: the step of every room ends when the whole batch has settled). A robot already at
    its slot does not move.

The controller does not plan around other robots; it keeps steering at its slot until it
arrives, stalls or runs out of time. A robot's tick is a few dozen scalar operations on
Python floats (faster than numpy on the few robots of a room); everything that touches
pybullet is one call per robot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import pybullet

from pimbot_rl.envs.bullet.layout import ROBOT_RADIUS, WHEEL_RADIUS, WHEEL_TRACK
from pimbot_rl.envs.bullet.world import BulletWorld


class DriveSettings(Protocol):
    """The controller's settings, read on every call (:class:`~.core.BulletEscapeRoomCore` has them)."""

    max_speed: float
    max_turn_rate: float
    deceleration: float
    heading_gain: float
    turn_in_place: float
    arrive_tolerance: float
    #: the limits below count control ticks of ``control_substeps`` physics steps each
    stall_ticks: int
    settle_ticks: int
    max_ticks: int
    control_substeps: int
    #: end each room's drive on its own (and freeze it) once its robots are all parked or stalled
    stop_idle_rooms: bool
    #: called every ``frame_every`` control ticks (``record_episode`` films with it), or None
    frame_hook: Callable[[], None] | None
    frame_every: int


class _Robot:
    """One robot's controller state during a :func:`drive`.

    Plain floats: a robot's tick is a few dozen scalar operations, which Python does faster
    than numpy on arrays of a few.
    """

    __slots__ = (
        "arrived",
        "arrived_for",
        "best",
        "body",
        "collided",
        "d",
        "distance",
        "energy",
        "err",
        "gx",
        "gy",
        "just_parked",
        "k",
        "last_progress",
        "ox",
        "oy",
        "parked",
        "px",
        "py",
        "room",
        "sign",
        "x",
        "y",
        "yaw",
        "yaw_offset",
    )

    def __init__(self, k: int, body: int, room: int, goal: np.ndarray, origin: np.ndarray) -> None:
        self.k, self.body, self.room = k, body, room
        self.gx, self.gy = float(goal[0]), float(goal[1])
        self.ox, self.oy = float(origin[0]), float(origin[1])
        self.best, self.last_progress, self.arrived_for = math.inf, 0, 0
        self.arrived, self.err, self.just_parked = False, 0.0, False
        self.energy, self.distance, self.collided = 0.0, 0.0, False

    def see(self, x: float, y: float, yaw: float) -> None:
        self.x, self.y, self.yaw = x, y, yaw
        self.d = math.hypot(self.gx - x, self.gy - y)


def drive(
    world: BulletWorld, target: np.ndarray, settings: DriveSettings, skip: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Drive robot ``i`` of room ``b`` to its slot of zone ``target[b, i]`` until all settle.

    Per control tick: read the poses of the robots of the rooms still driving (a parked robot
    is read too: another robot may hit it), compute the wheel commands of the robots still
    driving and send them, advance the physics ``control_substeps`` steps and integrate
    ``|torque * velocity| * dt`` of their wheels after each. A robot that has arrived brakes
    for ``settle_ticks`` ticks and is then *parked*: put to sleep, so that Bullet stops
    simulating it (it wakes if another robot hits it).

    With ``stop_idle_rooms`` a room's drive ends as soon as all its robots are parked or
    stalled: its stalled robots are stopped and put to sleep, and the room is frozen
    (:meth:`BulletWorld.freeze`), so it costs nothing while the other rooms drive on and its
    outcome is the one it would have alone. Rooms where no robot has to move are not
    simulated at all, and at the end of the step every robot is at rest. Without it (v0) every
    room drives until every robot of the batch is parked or stalled (stalled robots keep
    pushing meanwhile), and robots cut off by the time limit keep their velocity into the next
    step.

    Args:
        world: the built world; ``target`` is ``[world.n_rooms, N]`` zone indices.
        target: the zone every robot drives to.
        settings: gains, limits, scheduling and the frame hook.
        skip: ``[rooms]`` bool, rooms not to simulate at all (their robots stay where they
            are, whatever their target); only with ``stop_idle_rooms``.

    Returns:
        ``energy`` ``[R]`` (J, both wheel motors' work) and ``distance`` ``[R]`` (m, the base's
        path on the floor) of every robot (R = rooms x N), and the step's diagnostics:
        ``ticks`` (control ticks of the longest room), ``sim_time`` (s), ``room_ticks``
        ``[rooms]`` (control ticks each room drove) and ``collided`` ``[R]`` (the robot came
        within contact range of another robot or a wall).
    """
    n, n_rooms = world.n_agents, world.n_rooms
    k_sub, dt = settings.control_substeps, world.time_step
    tol, decel = settings.arrive_tolerance, 2 * settings.deceleration
    tol3, half_pi, pi, two_pi = 3 * tol, math.pi / 2, math.pi, 2 * math.pi
    vmax, wmax, gain = settings.max_speed, settings.max_turn_rate, settings.heading_gain
    stall, settle, turn_in_place = settings.stall_ticks, settings.settle_ticks, settings.turn_in_place
    max_ticks, stop_idle = settings.max_ticks, settings.stop_idle_rooms
    k_track = WHEEL_TRACK / 2
    wall_x, wall_y = (h - ROBOT_RADIUS - 0.01 for h in world.layout.half_size)
    touch2 = (2 * ROBOT_RADIUS + 0.01) ** 2
    limit = world.max_wheel_speed * WHEEL_RADIUS
    forces = [world.wheel_torque] * 2
    stop = [0.0, 0.0]
    control = pybullet.VELOCITY_CONTROL
    set_motors, get_joints, get_pose, wheels = (
        world.set_motors,
        world.get_joints,
        world.get_pose,
        world.wheels,
    )
    step_simulation, atan2, hypot, sqrt, cos = (
        world.step_simulation,
        math.atan2,
        math.hypot,
        math.sqrt,
        math.cos,
    )

    origin = np.repeat(world.origin, n, 0)  # [R, 2]
    goal = origin + world.layout.slot[target.reshape(-1), np.tile(np.arange(n), n_rooms)]
    xy, yaw = world.read_poses()
    # Robots already at their slot (within the arrival hysteresis) stay parked; the others
    # are woken up.
    parked = np.hypot(*(goal - xy).T) < 3 * tol
    if stop_idle:  # rooms where nobody moves are not simulated at all
        idle = parked.reshape(n_rooms, n).all(-1)
        if skip is not None:
            idle |= skip
        live_rooms = np.flatnonzero(~idle)
        if len(live_rooms):  # (frozen only while another room is simulated: freezing costs too)
            # (the robots of idle rooms are asleep: placed, or at rest since the last step)
            world.freeze(np.flatnonzero(idle))
            world.thaw(live_rooms)
    else:
        live_rooms = np.arange(n_rooms)
    robots = world.robot_ids
    rooms: list[list[_Robot]] = []  # the live rooms' robots
    for b in live_rooms.tolist():
        room = [_Robot(k, robots[k], b, goal[k], origin[k]) for k in range(b * n, (b + 1) * n)]
        for r in room:
            r.see(float(xy[r.k, 0]), float(xy[r.k, 1]), float(yaw[r.k]))
            r.parked = bool(parked[r.k])
            r.px, r.py = r.x, r.y
            # Forwards or backwards, chosen once per step: whichever needs the smaller turn.
            reverse = abs(_wrap_scalar(atan2(r.gy - r.y, r.gx - r.x) - r.yaw)) > half_pi
            r.yaw_offset, r.sign = (pi, -1.0) if reverse else (0.0, 1.0)
            if not r.parked:
                world.wake(r.body)
        rooms.append(room)
    energy = np.zeros(n * n_rooms)
    distance = np.zeros(n * n_rooms)
    collided = np.zeros(n * n_rooms, dtype=bool)
    room_ticks = np.zeros(n_rooms, dtype=np.int64)

    def finish(room: list[_Robot]) -> None:
        for r in room:
            energy[r.k], distance[r.k], collided[r.k] = r.energy, r.distance, r.collided
        room_ticks[room[0].room] = tick

    live = [r for room in rooms for r in room]
    active = [r for r in live if not r.parked]
    tick = 0
    while rooms:
        changed = False
        for r in live:
            # A parked robot that moved was hit and woken by Bullet: control it again. It must
            # arrive and settle anew before it is parked again.
            # (Bullet still integrates a body on the step it is put to sleep, so a parked
            # robot's reference pose is read one tick after parking.)
            if r.just_parked:
                r.px, r.py = r.x, r.y
            woken = r.parked and not r.just_parked and (r.x != r.px or r.y != r.py)
            if woken:
                r.arrived_for = 0
            err = atan2(r.gy - r.y, r.gx - r.x) - r.yaw - r.yaw_offset
            err = (err + pi) % two_pi - pi
            abs_err = abs(err)
            d = r.d
            near = d < tol3
            # Arrived: within the tolerance, or driving past the slot close by (the slot is
            # behind); the hysteresis keeps a robot that is nudged a little from restarting.
            arrived = near if r.arrived_for > 0 else (d < tol or (near and abs_err > half_pi))
            r.arrived_for = r.arrived_for + 1 if arrived else 0
            r.arrived, r.err = arrived, err
            park = not r.parked and r.arrived_for > settle
            progress = d + 0.1 * abs_err
            if progress < r.best - 5e-3:
                r.best, r.last_progress = progress, tick
            if park:
                world.sleep(r.body)
                r.parked = changed = True
            elif woken:
                r.parked, changed = False, True
            r.just_parked = park
            if abs(r.x - r.ox) > wall_x or abs(r.y - r.oy) > wall_y:
                r.collided = True
        for room in rooms:  # robots within contact range of each other
            for i, a in enumerate(room):
                for c in room[i + 1 :]:
                    if (a.x - c.x) ** 2 + (a.y - c.y) ** 2 < touch2:
                        a.collided = c.collided = True
        if tick == max_ticks:
            break
        if stop_idle:
            going = []
            for room in rooms:
                if all(r.parked or tick - r.last_progress >= stall for r in room):
                    # this room is finished: stop its stalled robots where they are
                    for r in room:
                        if not r.parked:
                            set_motors(r.body, wheels, control, targetVelocities=stop, forces=forces)
                            world.sleep(r.body)
                    finish(room)
                    changed = True
                else:
                    going.append(room)
            if len(going) < len(rooms):
                if going:  # freeze the finished rooms while the others drive on
                    done = {id(room) for room in going}
                    world.freeze(np.array([room[0].room for room in rooms if id(room) not in done]))
                rooms = going
                live = [r for room in rooms for r in room]
                if not rooms:
                    break
        elif all(r.parked or tick - r.last_progress >= stall for r in live):
            break
        if changed:
            active = [r for r in live if not r.parked]
        # Unicycle command (v, w) -> wheel speeds, scaled together on saturation so that
        # the curvature is kept; arrived robots brake, misaligned ones turn on the spot.
        for r in active:
            if r.arrived:
                w = stop
            else:
                err = r.err
                speed = 0.0 if abs(err) > turn_in_place else min(vmax, sqrt(decel * r.d)) * cos(err) * r.sign
                turn = min(max(gain * err, -wmax), wmax) * k_track
                scale = min(1.0, limit / (abs(speed) + abs(turn) + 1e-9)) / WHEEL_RADIUS
                w = [(speed - turn) * scale, (speed + turn) * scale]
            set_motors(r.body, wheels, control, targetVelocities=w, forces=forces)
        for _ in range(k_sub):
            step_simulation()
            for r in active:
                s0, s1 = get_joints(r.body, wheels)
                r.energy += dt * (abs(s0[1] * s0[3]) + abs(s1[1] * s1[3]))
        tick += 1
        if settings.frame_hook is not None and tick % settings.frame_every == 0:
            settings.frame_hook()
        for r in live:
            (x, y, _), (_, _, qz, qw) = get_pose(r.body)
            r.distance += hypot(x - r.x, y - r.y)
            # Yaw of a robot that stays upright (|roll|, |pitch| < 0.02 rad): the heading
            # error of ignoring the tilt is second order in it.
            r.see(x, y, 2 * atan2(qz, qw))
    if rooms:  # out of time (or, v0, the whole batch settled): stop where they are
        for r in active:
            set_motors(r.body, wheels, control, targetVelocities=stop, forces=forces)
        for room in rooms:
            if stop_idle:  # every robot at rest between env steps
                for r in room:
                    if not r.parked:
                        world.sleep(r.body)
            finish(room)
    return (
        energy,
        distance,
        {
            "ticks": tick,
            "sim_time": tick * dt * k_sub,
            "room_ticks": room_ticks,
            "collided": collided,
        },
    )


def _wrap_scalar(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi
