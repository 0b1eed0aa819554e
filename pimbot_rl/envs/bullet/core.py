"""The robot room's game core: Escape Room whose moves are driven by pybullet robots.

Zone rule for robots that end in no zone
    Zones are disjoint rectangles. After the robots have driven (:mod:`.controller`), each
    robot's zone is read from its base position. A robot whose base ends outside every zone
    (it was blocked on the way, or the time ran out) **counts as still being in the zone it
    left**: the move failed, so it gets the "stayed" reward (0), it does not count at the lever
    and it is not through the door. Its physical pose is kept; the next step drives it on from
    where it really is. A robot that ends in a zone other than its target (pushed, or still
    crossing the start zone when the time ran out) counts as being in that zone.
    ``("agents", "blocked")`` is true whenever the zone reached differs from the target.

Everything else (the start positions, the rules applied to the zones reached, the running
totals given, the observation, the extras, the specs and the optimum) is that of
:class:`~pimbot_rl.envs.EscapeRoomCore`, which this core extends.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torchrl.data import Categorical, Unbounded

from pimbot_rl import keys
from pimbot_rl.envs.bullet.controller import drive
from pimbot_rl.envs.bullet.layout import RoomLayout
from pimbot_rl.envs.bullet.planar import PlanarWorld
from pimbot_rl.envs.bullet.world import BulletWorld
from pimbot_rl.envs.common import State, StepOutput, _check_int, masked_reset
from pimbot_rl.envs.escape_room import EscapeRoomCore

#: the state entries of the abstract room (the robot room adds ``pose``)
_RULES_STATE = ("position", "total_given", "t")

#: The physics and scheduling presets of ``physics=`` (explicit keyword arguments override
#: them). ``"v0"`` is the robot room as first released (physics and control at 20 Hz, every
#: room of a batch driven until the whole batch has settled); ``"fast"`` (the default) steps
#: physics and control at 15 Hz, ends and freezes every room on its own, and creates the zone
#: and door visuals only for rendering. ``"lite"`` is ``fast`` with a cheaper contact model and
#: 12 Hz: wheels and casters collide only with the floor and the chassis only with the walls
#: and the other robots (``collision_filter``), and the wheels touch the floor through sphere
#: collision shapes of the wheel radius (``wheel_shape``); 1.1-1.4x less CPU time than ``fast``,
#: no outcome of the lanes layout changed, but a robot's energy differs from v0's by ~23 %
#: (median; fast: ~7 %). ``"planar"`` keeps lite's 12 Hz control but moves the robots with
#: the planar model of :mod:`.planar` instead of Bullet's multibody (``robot_model``): 4.6-8x
#: less CPU time than the issue-16 baseline and 2-3x less than lite, no outcome of the lanes
#: layout changed, but a robot stops ~3 cm short of its slot and its energy is about half of
#: v0's (no contact-solver losses while cruising). ``benchmarks/bench_bullet.py --accuracy``
#: measures them, and what each difference costs in accuracy (docs/results/ROBOTS.md).
PHYSICS_PRESETS: dict[str, dict[str, Any]] = {
    "v0": {
        "time_step": 1.0 / 20.0,
        "control_substeps": 1,
        "solver_iterations": 10,
        "stop_idle_rooms": False,
        "eager_visuals": True,
        "collision_filter": False,
        "wheel_shape": "cylinder",
        "robot_model": "bullet",
    },
    "fast": {
        "time_step": 1.0 / 15.0,
        "control_substeps": 1,
        "solver_iterations": 10,
        "stop_idle_rooms": True,
        "eager_visuals": False,
        "collision_filter": False,
        "wheel_shape": "cylinder",
        "robot_model": "bullet",
    },
    "lite": {
        "time_step": 1.0 / 12.0,
        "control_substeps": 1,
        "solver_iterations": 10,
        "stop_idle_rooms": True,
        "eager_visuals": False,
        "collision_filter": True,
        "wheel_shape": "sphere",
        "robot_model": "bullet",
    },
    "planar": {
        "time_step": 1.0 / 12.0,
        "control_substeps": 1,
        "solver_iterations": 10,
        "stop_idle_rooms": True,
        "eager_visuals": False,
        "collision_filter": False,
        "wheel_shape": "cylinder",
        "robot_model": "planar",
    },
}
#: the robot models of ``robot_model=``: Bullet's multibody from the URDF, or the planar model
ROBOT_MODELS = {"bullet": BulletWorld, "planar": PlanarWorld}


class BulletEscapeRoomCore(EscapeRoomCore):
    """ER(N, M) dynamics with the robots' zones computed by pybullet (:mod:`pimbot_rl.envs.bullet`).

    The core owns a :class:`~.world.BulletWorld` (one private pybullet client, ``DIRECT``
    mode, so several cores coexist in a process), (re)built on a reset whose batch size
    differs from the current one; ``B = prod(batch_shape)`` rooms are laid out in a grid. The
    core is *stateful*: ``state`` must be the latest state it returned.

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
        physics: the preset (:data:`PHYSICS_PRESETS`: ``"fast"``, ``"v0"``, ``"lite"`` or
            ``"planar"``) that gives ``time_step``, ``control_substeps``, ``stop_idle_rooms``,
            ``eager_visuals``, ``solver_iterations``, ``collision_filter``, ``wheel_shape`` and
            ``robot_model`` their values when they are ``None``.
        time_step: physics time step (s). ``fast``'s 1/15 s changes no outcome of the lanes
            layout and moves a robot's final position by ~1 cm (median) against v0's 1/20 s;
            1/10 s changes lanes outcomes (a robot can leave its lane). Parked robots sleep, so
            they stay still at any time step.
        control_substeps: physics steps per control tick (the controller reads the poses and
            sets the wheel speeds once per tick of ``time_step * control_substeps``).
        stop_idle_rooms: end a room's drive as soon as its robots are all parked or stalled,
            and freeze it (it is no longer simulated, :mod:`.controller`); ``False`` drives
            every room until the whole batch has settled (v0).
        eager_visuals: build the zone, floor and door visuals with the world (v0) instead of
            on the first :meth:`render`.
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
        collision_filter: collision groups that let the wheels and casters touch only the
            floor and the chassis only the walls and the other robots' chassis (the pairs
            Bullet would otherwise test and find empty, or barely touching); changes the
            contact order, so the results differ a little from the unfiltered world's.
        wheel_shape: ``"cylinder"`` (the URDF's) or ``"sphere"``: the wheels' collision shapes
            become spheres of the wheel radius (one contact point on the floor instead of a
            line; needs ``collision_filter``, as the sphere sticks out of the chassis).
        robot_model: ``"bullet"`` (Bullet's multibody of the URDF) or ``"planar"`` (the planar
            model of :mod:`.planar`: same controller, rooms and rules; Bullet only draws the
            frames, and ``solver_iterations``, ``collision_filter`` and ``wheel_shape`` then
            shape only the drawn robots).

    Time limits (``max_drive_time``, ``stall_time``, ``settle_time``) are counted in control
    ticks, rounded.

    Examples:
        >>> import torch
        >>> core = BulletEscapeRoomCore(2, 1)
        >>> s = core.reset(None, None, torch.device("cpu"), None, torch.Size([2]))
        >>> s, out = core.step(s, torch.tensor([[0, 2], [1, 1]]), torch.zeros(2, 2, 2))
        >>> s["position"].tolist(), out.reward.tolist(), out.terminated.tolist()
        ([[0, 2], [1, 1]], [[-1.0, 10.0], [0.0, 0.0]], [True, False])
    """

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
        physics: str = "fast",
        time_step: float | None = None,
        control_substeps: int | None = None,
        stop_idle_rooms: bool | None = None,
        eager_visuals: bool | None = None,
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
        solver_iterations: int | None = None,
        collision_filter: bool | None = None,
        wheel_shape: str | None = None,
        robot_model: str | None = None,
    ) -> None:
        super().__init__(n_agents, min_at_lever, max_steps, randomize)
        if physics not in PHYSICS_PRESETS:
            raise ValueError(f"physics must be one of {sorted(PHYSICS_PRESETS)}, got {physics!r}")
        preset = PHYSICS_PRESETS[physics]
        time_step = preset["time_step"] if time_step is None else time_step
        control_substeps = preset["control_substeps"] if control_substeps is None else control_substeps
        solver_iterations = preset["solver_iterations"] if solver_iterations is None else solver_iterations
        stop_idle_rooms = preset["stop_idle_rooms"] if stop_idle_rooms is None else stop_idle_rooms
        eager_visuals = preset["eager_visuals"] if eager_visuals is None else eager_visuals
        collision_filter = preset["collision_filter"] if collision_filter is None else collision_filter
        wheel_shape = preset["wheel_shape"] if wheel_shape is None else wheel_shape
        robot_model = preset["robot_model"] if robot_model is None else robot_model
        if robot_model not in ROBOT_MODELS:
            raise ValueError(f"robot_model must be one of {sorted(ROBOT_MODELS)}, got {robot_model!r}")
        self.robot_model = robot_model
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
        self.layout = RoomLayout.make(layout, n_agents, zone_spacing, slot_spacing)
        self.layout_name = layout
        self.physics = physics
        self.time_step = float(time_step)
        self.control_substeps = _check_int("control_substeps", control_substeps, 1)
        flags = {
            "stop_idle_rooms": stop_idle_rooms,
            "eager_visuals": eager_visuals,
            "collision_filter": collision_filter,
        }
        for name, flag in flags.items():
            if not isinstance(flag, bool):
                raise ValueError(f"{name} must be a bool, got {flag!r}")
        self.stop_idle_rooms = stop_idle_rooms
        #: the control period (s): one tick of the controller
        self.control_period = self.time_step * self.control_substeps
        self.max_ticks = max(1, round(max_drive_time / self.control_period))
        self.stall_ticks = max(1, round(stall_time / self.control_period))
        self.settle_ticks = max(1, round(settle_time / self.control_period))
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
        self.frame_every = max(1, round(0.15 / self.control_period))
        #: Diagnostics of the last step (numpy, flat over rooms): ``ticks``, ``collided``.
        self.last_step_info: dict[str, Any] = {}
        #: The physical rooms (built on the first reset).
        self.world = ROBOT_MODELS[robot_model](
            n_agents,
            self.layout,
            time_step=self.time_step,
            solver_iterations=self.solver_iterations,
            wheel_torque=self.wheel_torque,
            eager_visuals=eager_visuals,
            collision_filter=collision_filter,
            wheel_shape=wheel_shape,
        )

    # ------------------------------------------------------------- GameCore
    def initial_state(
        self, batch_shape: torch.Size, device: torch.device, generator: torch.Generator | None
    ) -> State:
        """A full reset (see :meth:`reset`): every robot back at its start pose."""
        return self.reset(None, None, device, generator, batch_shape)

    def reset(self, state, mask, device, generator, batch_shape) -> State:
        """Reset the rooms where ``mask`` is true as the abstract room does, and teleport *their* robots.

        A reset of every room (``state`` or ``mask`` None) with a new batch size rebuilds
        the physical world for ``prod(batch_shape)`` rooms.
        """
        batch_shape = torch.Size(batch_shape)
        n_rooms = math.prod(batch_shape)
        # the abstract room's fresh state: the same start positions, drawn the same way
        fresh = super().initial_state(batch_shape, device, generator)
        if state is None or mask is None:
            if n_rooms != self.world.n_rooms or not self.world.built:
                self.world.build(n_rooms)
            rooms = np.arange(n_rooms)
            new_state = fresh
        else:
            if n_rooms != self.world.n_rooms:
                raise ValueError(
                    f"partial reset with batch_shape {tuple(batch_shape)} on a world of {self.world.n_rooms} rooms"
                )
            mask = mask.to(device).reshape(batch_shape).bool()
            rooms = np.flatnonzero(mask.reshape(-1).cpu().numpy())
            new_state = masked_reset(fresh, {k: state[k] for k in _RULES_STATE}, mask)
        flat = new_state["position"].reshape(n_rooms, self.n_agents).cpu().numpy()
        self.world.place(rooms, flat[rooms])
        self.world.show_door(rooms, np.zeros(len(rooms), dtype=bool))
        pose = torch.as_tensor(self.world.local_poses(), dtype=torch.float32, device=device)
        return {**new_state, "pose": pose.reshape(*batch_shape, self.n_agents, 3)}

    def step(self, state: State, action: torch.Tensor, incentive: torch.Tensor) -> tuple[State, StepOutput]:
        """Drive every robot to its target zone, then apply the rules to the zones reached."""
        return self._step(state, action, incentive, None)

    def step_live(
        self, state: State, action: torch.Tensor, incentive: torch.Tensor, live: torch.Tensor
    ) -> tuple[State, StepOutput]:
        """:meth:`step`, simulating only the rooms where ``live`` is true (with ``stop_idle_rooms``).

        The robots of the other rooms do not move: those rooms count as everyone having
        stayed, with no energy or distance, and cost nothing.
        """
        return self._step(state, action, incentive, live if self.stop_idle_rooms else None)

    def _step(
        self, state: State, action: torch.Tensor, incentive: torch.Tensor, live: torch.Tensor | None
    ) -> tuple[State, StepOutput]:
        batch_shape = state["t"].shape
        n_rooms, n = math.prod(batch_shape), self.n_agents
        if tuple(action.shape) != (*batch_shape, n) or n_rooms != self.world.n_rooms:
            raise ValueError(
                f"action must have shape {[*batch_shape, n]} for a world of {self.world.n_rooms} "
                f"rooms, got {list(action.shape)}"
            )
        device = state["position"].device
        target = action.reshape(n_rooms, n).long().cpu().numpy()
        previous = state["position"].reshape(n_rooms, n).cpu().numpy()
        skip = None if live is None else ~live.reshape(-1).cpu().numpy()
        energy, distance, self.last_step_info = drive(self.world, target, self, skip)
        local = self.world.local_poses()  # [B, N, 3]
        zone = self.layout.zone_of(local[..., :2])
        reached = np.where(zone < 0, previous, zone)  # the zone rule (module docstring)
        if skip is not None:  # skipped rooms: nobody moved
            reached[skip] = previous[skip]
            target = np.where(skip[:, None], previous, target)

        # the abstract room's step, on the zones the robots reached instead of their targets
        reached_t = torch.as_tensor(reached, device=device).reshape(*batch_shape, n)
        new_state, out = super().step(state, reached_t, incentive)
        new_state["pose"] = torch.as_tensor(local, dtype=torch.float32, device=device).reshape(
            *batch_shape, n, 3
        )
        door_open = out.extras[keys.DOOR_OPEN]
        self.world.show_door(np.arange(n_rooms), door_open.reshape(-1).cpu().numpy())

        def per_agent(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
            return torch.as_tensor(x, device=device).to(dtype).reshape(*batch_shape, n, 1)

        out.extras[keys.ENERGY] = per_agent(energy, torch.float32)
        out.extras[keys.DISTANCE] = per_agent(distance, torch.float32)
        out.extras[keys.BLOCKED] = per_agent(reached != target, torch.bool)
        out.extras[keys.COLLIDED] = per_agent(self.last_step_info["collided"], torch.bool)
        return new_state, out

    # -------------------------------------------------------------- extras
    def extra_specs(self) -> dict:
        """The abstract room's extra specs plus the robots' energy, distance and ``blocked``."""
        n = self.n_agents
        return {
            **super().extra_specs(),
            keys.ENERGY: Unbounded(shape=(n, 1), dtype=torch.float32),
            keys.DISTANCE: Unbounded(shape=(n, 1), dtype=torch.float32),
            keys.BLOCKED: Categorical(2, shape=(n, 1), dtype=torch.bool),
            keys.COLLIDED: Categorical(2, shape=(n, 1), dtype=torch.bool),
        }

    def initial_extras(self, state: State) -> dict:
        """The abstract room's initial extras plus zero energy, distance and ``blocked``."""
        extras = super().initial_extras(state)
        zeros = torch.zeros((*state["t"].shape, self.n_agents, 1), device=state["t"].device)
        extras[keys.ENERGY] = zeros
        extras[keys.DISTANCE] = zeros.clone()
        extras[keys.BLOCKED] = torch.zeros_like(zeros, dtype=torch.bool)
        extras[keys.COLLIDED] = torch.zeros_like(zeros, dtype=torch.bool)
        return extras

    # ------------------------------------------------------------ rendering
    def render(
        self, room: int = 0, width: int = 320, height: int = 240, top_down: bool = False
    ) -> np.ndarray:
        """RGB ``uint8`` frame ``(height, width, 3)`` of room ``room`` (TinyRenderer, headless)."""
        return self.world.render(room, width, height, top_down)

    def close(self) -> None:
        """Disconnect the pybullet client (a later reset reconnects)."""
        self.world.close()
