"""Escape Room ER(N, M) — the social dilemma of LIO (Yang et al., NeurIPS 2020).

=====================  ==========================================================
Agents                 ``N >= 2`` in one group ``"agents"``
Actions                ``("agents", "action")`` Categorical(3) ``[*B, N]``:
                       0 = go to the lever, 1 = go to the start, 2 = go to the door
Incentives (input)     ``("agents", "incentive")`` ``[*B, N, N]``, row i = what agent i
                       gives every agent j this step (diagonal ignored, optional)
Observation            ``("agents", "observation")`` ``[*B, N, 4N - 1]``:
                       ``[onehot3(pos_i), onehot3(pos_j) j != i, total_given_i[j] j != i]``
Reward                 ``("agents", "reward")`` ``[*B, N, 1]``, extrinsic only:
                       +10 through an open door, 0 for staying, -1 for moving
Door                   open iff at least M agents chose the lever on this step
Episode end            terminated: the door was open and someone is at the door;
                       truncated: ``max_steps`` (default 5) reached
Extras                 ``("agents", "position")`` ``[*B, N]``,
                       ``("agents", "total_given")`` ``[*B, N, N]``,
                       ``("agents", "incentive_received" | "incentive_given")`` ``[*B, N, 1]``,
                       ``door_open`` ``[*B, 1]``, ``step_count`` ``[*B, 1]``
=====================  ==========================================================

The rules themselves live in :mod:`pimbot_rl.envs.rules` (shared with the pybullet room).

Version History:
    * v0: first release, matches the LIO reference ``room_symmetric`` environment.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torchrl.data import Categorical, Unbounded

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.envs.common import GameCore, SocialDilemmaEnv, State, StepOutput, _check_int
from pimbot_rl.envs.games import ESCAPE_ROOM


class EscapeRoomCore(GameCore):
    """Pure-tensor dynamics of ER(N, M) (see the module docstring).

    State: ``position`` ``[*B, N]`` int64, ``total_given`` ``[*B, N, N]`` float, ``t`` ``[*B]``.

    Examples:
        >>> import torch
        >>> core = EscapeRoomCore(2, 1)
        >>> s = core.initial_state(torch.Size([3]), torch.device("cpu"), None)
        >>> s, out = core.step(s, torch.tensor([[0, 2]] * 3), torch.zeros(3, 2, 2))
        >>> out.reward[0].tolist(), bool(out.terminated.all())
        ([-1.0, 10.0], True)
    """

    n_actions = rules.N_POSITIONS
    game = ESCAPE_ROOM
    stay_action = ESCAPE_ROOM.stay_action

    def __init__(self, n_agents: int, min_at_lever: int, max_steps: int = 5, randomize: bool = False):
        rules.validate_escape_room(n_agents, min_at_lever)
        self.n_agents = n_agents
        self.min_at_lever = min_at_lever
        self.max_steps = _check_int("max_steps", max_steps, 1)
        if isinstance(randomize, (str, bytes)) or randomize not in (True, False):
            raise ValueError(f"randomize must be True or False, got {randomize!r}")
        self.randomize = bool(randomize)
        self.obs_dim = rules.escape_room_obs_dim(n_agents)
        #: ``[R]`` int64 M of every room along the first batch dim, or ``None``: every room's M
        #: is :attr:`min_at_lever` (:meth:`set_room_min_at_lever`)
        self.room_min_at_lever: torch.Tensor | None = None

    def set_room_min_at_lever(self, values: Sequence[int] | None) -> None:
        """Give every room along the first batch dim its own M (``None``: all rooms use ``min_at_lever``).

        Rooms of one batch then play ER(N, M_r) side by side: the door of room ``r`` opens
        when at least ``values[r]`` agents chose the lever (a packed trainer trains ER(4,2)
        and ER(4,3) jobs as one batch this way). Every step's batch must then have
        ``len(values)`` rows first (more batch dims may follow); anything else is an error.

        Examples:
            >>> import torch
            >>> core = EscapeRoomCore(4, 2)
            >>> core.set_room_min_at_lever([2, 3])
            >>> s = core.initial_state(torch.Size([2]), torch.device("cpu"), None)
            >>> _, out = core.step(s, torch.tensor([[0, 0, 2, 2]] * 2), torch.zeros(2, 4, 4))
            >>> out.extras["door_open"].flatten().tolist()  # two at the lever: enough for M = 2 only
            [True, False]
        """
        if values is None:
            self.room_min_at_lever = None
            return
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
            raise ValueError(f"room M values must be a non-empty sequence of ints, got {values!r}")
        for m in values:
            rules.validate_escape_room(self.n_agents, m)
        self.room_min_at_lever = torch.tensor([int(m) for m in values], dtype=torch.int64)

    def _min_at_lever_of(self, action: torch.Tensor) -> int | torch.Tensor:
        """M of every room of ``action``'s batch ``[*B, N]``: an int, or ``[R, 1, ...]`` per room."""
        ms = self.room_min_at_lever
        if ms is None:
            return self.min_at_lever
        batch = action.shape[:-1]
        if not batch or batch[0] != ms.shape[0]:
            raise ValueError(
                f"this core has an M for each of {ms.shape[0]} rooms along the first batch dim, "
                f"got a batch of shape {list(batch)}"
            )
        if ms.device != action.device:
            ms = self.room_min_at_lever = ms.to(action.device)
        return ms.view(ms.shape[0], *([1] * (len(batch) - 1)))

    def initial_state(self, batch_shape, device, generator) -> State:
        """Every agent at the start (or, with ``randomize``, at a position drawn from ``generator``)."""
        shape = (*batch_shape, self.n_agents)
        if self.randomize:
            position = torch.randint(0, rules.N_POSITIONS, shape, generator=generator, device=device)
        else:
            position = torch.full(shape, rules.START, dtype=torch.int64, device=device)
        return {
            "position": position,
            "total_given": torch.zeros((*shape, self.n_agents), device=device),
            "t": torch.zeros(batch_shape, dtype=torch.int64, device=device),
        }

    def observe(self, state: State) -> torch.Tensor:
        """``[*B, N, 4N - 1]``: the positions and the totals given (see the module docstring)."""
        return rules.escape_room_observation(state["position"], state["total_given"])

    def step(self, state: State, action: torch.Tensor, incentive: torch.Tensor):
        """One step of the rules (moves, door, rewards); the incentives sent add to ``total_given``."""
        out = rules.escape_room_step(state["position"], action, self._min_at_lever_of(action))
        new_state = {
            "position": out.position,
            "total_given": state["total_given"] + rules.off_diagonal(incentive),
            "t": state["t"] + 1,
        }
        extras = self.extras_of(new_state, out.door_open)
        return new_state, StepOutput(out.reward, out.terminated, extras)

    @staticmethod
    def extras_of(state: State, door_open: torch.Tensor) -> dict:
        """The extra outputs of ``state``: positions, totals given and ``door_open``."""
        # every step creates new state tensors, so the extras can alias them without copies
        return {
            keys.POSITION: state["position"],
            keys.TOTAL_GIVEN: state["total_given"],
            keys.DOOR_OPEN: door_open.unsqueeze(-1),
        }

    def extra_specs(self) -> dict:
        """Specs of the positions, the totals given and ``door_open``."""
        n = self.n_agents
        return {
            keys.POSITION: Categorical(rules.N_POSITIONS, shape=(n,), dtype=torch.int64),
            keys.TOTAL_GIVEN: Unbounded(shape=(n, n), dtype=torch.float32),
            keys.DOOR_OPEN: Categorical(2, shape=(1,), dtype=torch.bool),
        }

    def initial_extras(self, state: State) -> dict:
        """The extras of a fresh state, with the door closed."""
        door = torch.zeros(state["t"].shape, dtype=torch.bool, device=state["t"].device)
        return self.extras_of(state, door)

    @property
    def optimum(self) -> float:
        """Global optimum of the collective extrinsic return (docs/SCIENCE.md §1.3).

        Rooms of different M (:meth:`set_room_min_at_lever`) have no one optimum: an error.
        """
        ms = {self.min_at_lever} if self.room_min_at_lever is None else set(self.room_min_at_lever.tolist())
        if len(ms) > 1:
            raise ValueError(
                f"the rooms of this core have different M ({sorted(ms)}): no one optimum; "
                "use rules.escape_room_optimum(n_agents, M) per room"
            )
        return rules.escape_room_optimum(self.n_agents, ms.pop())


class EscapeRoomEnv(SocialDilemmaEnv):
    """Batched Escape Room ER(N, M) as a TorchRL environment (docs/SCIENCE.md §1).

    Args:
        n_agents: N, at least 2.
        min_at_lever: M, with ``1 <= M < N``.
        max_steps: episode limit T (default 5).
        randomize: start every agent at a uniformly random position instead of the start
            (drawn from the env's private generator, see :meth:`set_seed`).
        batch_size: any batch shape, e.g. ``()``, ``(64,)`` or ``(10, 8)``; all rooms are
            stepped together in pure torch.
        device: torch device.

    Keyword Args:
        validate_inputs: check the shape, dtype and range of actions and incentives on every
            step (default ``True``); a wrong action raises :class:`ValueError`, it is never
            clipped.
        incentives: whether agents can give incentives; ``False`` removes ``("agents", "incentive")``
            from the action spec (one action key, for standard TorchRL learners).
        **options: keyword options of :attr:`core_class` (the abstract room has none; the
            robot room's are its physics).

    Examples:
        >>> import torch
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> env = EscapeRoomEnv(2, 1, batch_size=(4,))
        >>> td = env.reset()
        >>> td["agents", "observation"].shape
        torch.Size([4, 2, 7])
        >>> td["agents", "action"] = torch.tensor([[0, 2]] * 4)
        >>> td = env.step(td)
        >>> td["next", "agents", "reward"][0].flatten().tolist(), td["next", "terminated"].all().item()
        ([-1.0, 10.0], True)
    """

    core: EscapeRoomCore
    #: the dynamics this env wraps (a subclass of :class:`EscapeRoomCore`: the robot room's)
    core_class: type[EscapeRoomCore] = EscapeRoomCore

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
        incentives: bool = True,
        **options: Any,
    ) -> None:
        core = self.core_class(n_agents, min_at_lever, max_steps, randomize, **options)
        super().__init__(
            core, batch_size=batch_size, device=device, validate_inputs=validate_inputs, incentives=incentives
        )
        self.min_at_lever = min_at_lever
        self.randomize = core.randomize

    @property
    def optimum(self) -> float:
        """Global optimum of the collective extrinsic return of this room."""
        return self.core.optimum

    def _repr_options(self) -> str:
        """What ``repr`` shows of the core's options, as ``"name=value, "`` (none here)."""
        return ""

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(n_agents={self.n_agents}, min_at_lever={self.min_at_lever}, "
            f"max_steps={self.max_steps}, randomize={self.randomize}, "
            f"{self._repr_options()}batch_size={tuple(self.batch_size)})"
        )
