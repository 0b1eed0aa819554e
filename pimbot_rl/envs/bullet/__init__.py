"""Escape Room ER(N, M) with pybullet-simulated differential-drive robots.

The PIMbot paper ran Escape Room with TurtleBot3 robots in Gazebo. This package is the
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
                       ``("agents", "distance")`` ``[*B, N, 1]`` (m),
                       ``("agents", "blocked")`` ``[*B, N, 1]`` bool (target zone missed)
                       and ``("agents", "collided")`` ``[*B, N, 1]`` bool (came within
                       contact range of a robot or wall)
=====================  ==========================================================

One env step
    Every robot drives to its own slot in its target zone with a closed-loop go-to-goal
    controller (:mod:`.controller`); then each robot's zone is read from its base position,
    and a robot that ends outside every zone counts as still being in the zone it left
    (:mod:`.core`). The abstract room's rules are applied to the zones reached.

Collisions
    Robots, walls and floor are rigid bodies and collide for real: a robot can push
    another one out of its slot or off its path (a parked robot that is hit wakes up and
    drives back to its slot), and two robots driving into each other can stall. The
    controller does not plan around other robots, and the zone rule decides the outcome.
    With the default ``layout="lanes"`` (lever, start and door on a line, every robot
    driving in its own lane) the robots of a room never touch, so the game is exactly the
    abstract one; ``layout="triangle"`` (start at the bottom, lever and door in the top
    corners, slots in rows) makes paths cross, and robots collide and sometimes block each
    other. ``("agents", "collided")`` (and :attr:`BulletEscapeRoomCore.last_step_info`) says
    which robots came within contact range of another robot or a wall during the step.

Physics
    Time step 1/15 s (control at the same rate), 10 solver iterations, robots at up to
    0.45 m/s (about twice a TurtleBot3 Burger) in rooms of 2.1 m x 1.1 m (N = 2), so a move
    to a neighbouring zone takes ~1.5 s of simulated time. ``energy`` is the mechanical
    work of both wheel motors, ``sum |torque * joint velocity| * dt`` over the physics steps
    (braking counts too); ``distance`` is the length of the base's path on the floor.
    ``physics="v0"`` gives the settings of the first release (1/20 s, every room of a batch
    driven until the whole batch has settled, visuals built eagerly); the presets are
    :data:`~.core.PHYSICS_PRESETS`, and ``benchmarks/bench_bullet.py`` measures their speed
    and what the faster ones cost in accuracy. ``physics="planar"`` replaces Bullet's multibody
    by a planar model of the same robot (:mod:`.planar`: velocity motors with Bullet's torque
    bound, the URDF's masses, wheels that do not slip, disc contacts), 2-3x cheaper than
    ``"lite"``; Bullet then only draws the frames.

Batching
    ``batch_size=[*B]`` rooms live side by side in *one* pybullet client (a grid, each
    room walled in, :mod:`.world`) and are stepped together by one ``stepSimulation`` loop.
    The solver runs a fixed number of iterations and parked robots are frozen; a room whose
    robots are all parked or stalled stops and is taken out of the simulation while the others
    drive on, so a room's outcome does not depend on the other rooms of the batch (up to
    float rounding in rooms with collisions), and a batched step costs what its rooms cost.
    :meth:`BulletEscapeRoomCore.step_live` also skips rooms whose episode has ended (the
    trainer's rollouts use it). A trainer can drive :class:`BulletEscapeRoomCore` directly,
    exactly like :class:`~pimbot_rl.envs.EscapeRoomCore` (any batch shape, flattened
    internally).

Modules
    :mod:`.layout` (robot geometry, zones and slots; numpy only), :mod:`.world` (the pybullet
    rooms), :mod:`.planar` (the planar robot model), :mod:`.controller` (the driving), :mod:`.core` (the game core), :mod:`.env` (the
    TorchRL env) and :mod:`.recording` (:func:`record_episode`).

Version History:
    * v2: ``physics="lite"`` (collision filter, sphere wheels, 12 Hz) and ``physics="planar"``
      (the planar robot model, ``robot_model="planar"``).
    * v1: physics presets (``physics="fast"``, the default: 15 Hz, rooms stop on their own;
      ``"v0"``: the first release's settings), ``step_live``, lazy visuals, the ``collided``
      extra, top-down labelled recordings.
    * v0: first release.
"""

from __future__ import annotations

from pimbot_rl.envs.bullet.core import BulletEscapeRoomCore
from pimbot_rl.envs.bullet.env import BulletEscapeRoomEnv
from pimbot_rl.envs.bullet.layout import (
    ROBOT_RADIUS,
    ROBOT_URDF,
    WHEEL_RADIUS,
    WHEEL_TRACK,
    RoomLayout,
    robot_urdf_path,
)
from pimbot_rl.envs.bullet.recording import record_episode
from pimbot_rl.envs.bullet.world import BulletWorld

__all__ = [
    "ROBOT_RADIUS",
    "ROBOT_URDF",
    "WHEEL_RADIUS",
    "WHEEL_TRACK",
    "BulletEscapeRoomCore",
    "BulletEscapeRoomEnv",
    "BulletWorld",
    "RoomLayout",
    "record_episode",
    "robot_urdf_path",
]
