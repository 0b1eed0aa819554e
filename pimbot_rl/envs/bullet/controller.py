"""How the robots drive during one env step: a batched closed-loop go-to-goal controller.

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
    progress for ``stall_time``), or after ``max_drive_time`` of simulated time. A robot
    already at its slot does not move.

The controller does not plan around other robots; it keeps steering at its slot until it
arrives, stalls or runs out of time. All wheel commands are computed with batched numpy
maths over every robot of every room.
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
    stall_ticks: int
    settle_ticks: int
    max_ticks: int
    #: called every ``frame_every`` control ticks (``record_episode`` films with it), or None
    frame_hook: Callable[[], None] | None
    frame_every: int


def drive(
    world: BulletWorld, target: np.ndarray, settings: DriveSettings
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Drive robot ``i`` of room ``b`` to its slot of zone ``target[b, i]`` until all settle.

    Per control tick (= one ``stepSimulation`` of the world's time step): read every pose,
    compute every wheel command with batched numpy maths, send them to the robots still
    driving, step the physics once and integrate ``|torque * velocity| * dt`` of their wheels.
    A robot that has arrived brakes for ``settle_ticks`` ticks and is then *parked*: put
    to sleep, so that Bullet stops simulating it (it wakes if another robot hits it).
    Parked robots are frozen, so a room's result does not depend on how long the other
    rooms of the batch keep the loop running.

    Args:
        world: the built world; ``target`` is ``[world.n_rooms, N]`` zone indices.
        target: the zone every robot drives to.
        settings: gains, limits and the frame hook.

    Returns:
        ``energy`` ``[R]`` (J, both wheel motors' work) and ``distance`` ``[R]`` (m, the base's
        path on the floor) of every robot (R = rooms x N), and the step's diagnostics:
        ``ticks``, ``sim_time`` (s) and ``collided`` ``[R]`` (the robot came within contact
        range of another robot or a wall).
    """
    n, n_rooms = world.n_agents, world.n_rooms
    n_robots = n * n_rooms
    origin = np.repeat(world.origin, n, 0)  # [R, 2]
    goal = origin + world.layout.slot[target.reshape(-1), np.tile(np.arange(n), n_rooms)]
    dt, tol, decel = world.time_step, settings.arrive_tolerance, 2 * settings.deceleration
    vmax, wmax, gain = settings.max_speed, settings.max_turn_rate, settings.heading_gain
    stall = settings.stall_ticks
    k_track = WHEEL_TRACK / 2
    wall = np.array(world.layout.half_size) - ROBOT_RADIUS - 0.01
    touch2 = (2 * ROBOT_RADIUS + 0.01) ** 2
    not_self = ~np.eye(n, dtype=bool)
    energy = np.zeros(n_robots)
    distance = np.zeros(n_robots)
    collided = np.zeros(n_robots, dtype=bool)
    best = np.full(n_robots, np.inf)
    last_progress = np.zeros(n_robots, dtype=np.int64)
    arrived_for = np.zeros(n_robots, dtype=np.int64)
    wheel = np.zeros((n_robots, 2))
    forces = [world.wheel_torque] * 2
    control = pybullet.VELOCITY_CONTROL
    set_motors, get_joints, wheels = world.set_motors, world.get_joints, world.wheels
    robots = world.robot_ids

    xy, yaw = world.read_poses()
    delta = goal - xy
    d = np.hypot(delta[:, 0], delta[:, 1])
    # Robots already at their slot (within the arrival hysteresis) stay parked; the others
    # are woken up.
    parked = d < 3 * tol
    for k in np.flatnonzero(~parked).tolist():
        world.wake(robots[k])
    parked_xy = xy.copy()
    just_parked = np.zeros(n_robots, dtype=bool)
    active = np.flatnonzero(~parked)
    active_ids = [robots[k] for k in active.tolist()]
    # Forwards or backwards, chosen once per step: whichever needs the smaller turn.
    reverse = np.abs(_wrap(np.arctan2(delta[:, 1], delta[:, 0]) - yaw)) > math.pi / 2
    yaw_offset = np.where(reverse, math.pi, 0.0)
    sign = np.where(reverse, -1.0, 1.0)
    tol3, half_pi, limit = 3 * tol, math.pi / 2, world.max_wheel_speed * WHEEL_RADIUS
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
        park = ~parked & (arrived_for > settings.settle_ticks)
        progress = d + 0.1 * abs_err
        improved = progress < best - 5e-3
        best = np.where(improved, progress, best)
        last_progress = np.where(improved, tick, last_progress)
        pts = xy.reshape(n_rooms, n, 2)
        gap2 = ((pts[:, :, None] - pts[:, None]) ** 2).sum(-1)
        collided |= ((gap2 < touch2) & not_self).any(-1).reshape(-1) | (np.abs(xy - origin) > wall).any(-1)
        if (park | woken).any():
            for k in np.flatnonzero(park).tolist():
                world.sleep(robots[k])
            parked = (parked & ~woken) | park
            active = np.flatnonzero(~parked)
            active_ids = [robots[k] for k in active.tolist()]
        just_parked = park
        if tick == settings.max_ticks or (parked | (tick - last_progress >= stall)).all():
            break
        # Unicycle command (v, w) -> wheel speeds, scaled together on saturation so that
        # the curvature is kept; arrived robots brake, misaligned ones turn on the spot.
        speed = np.minimum(vmax, np.sqrt(decel * d)) * np.cos(err) * sign
        speed[(abs_err > settings.turn_in_place) | arrived] = 0.0
        turn = np.minimum(np.maximum(gain * err, -wmax), wmax) * k_track
        turn[arrived] = 0.0
        scale = np.minimum(1.0, limit / (np.abs(speed) + np.abs(turn) + 1e-9)) / WHEEL_RADIUS
        wheel[:, 0] = (speed - turn) * scale
        wheel[:, 1] = (speed + turn) * scale
        for body, w in zip(active_ids, wheel[active].tolist()):
            set_motors(body, wheels, control, targetVelocities=w, forces=forces)
        world.step_simulation()
        energy[active] += dt * np.array(
            [
                abs(s0[1] * s0[3]) + abs(s1[1] * s1[3])
                for s0, s1 in (get_joints(body, wheels) for body in active_ids)
            ]
        )
        tick += 1
        if settings.frame_hook is not None and tick % settings.frame_every == 0:
            settings.frame_hook()
        xy_new, yaw = world.read_poses()
        step = xy_new - xy
        distance += np.hypot(step[:, 0], step[:, 1])
        xy = xy_new
        delta = goal - xy
        d = np.hypot(delta[:, 0], delta[:, 1])
    for body in active_ids:  # stalled or out of time: stop where they are
        set_motors(body, wheels, control, targetVelocities=[0.0, 0.0], forces=forces)
    return energy, distance, {"ticks": tick, "sim_time": tick * dt, "collided": collided}


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + math.pi) % (2 * math.pi) - math.pi
