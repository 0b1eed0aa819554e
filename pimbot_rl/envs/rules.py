"""The game rules of Escape Room and the memory-1 Iterated Prisoner's Dilemma, in pure torch.

This module is the single source of truth for the dynamics of every environment in
pimbot_rl: :class:`~pimbot_rl.envs.EscapeRoomEnv`, :class:`~pimbot_rl.envs.BulletEscapeRoomEnv`
(which computes the *zones its robots actually reached* with physics and then calls
:func:`escape_room_step` on them) and :class:`~pimbot_rl.envs.IteratedPrisonersDilemmaEnv`.
It knows nothing about TorchRL, learning or pybullet: every function maps tensors to tensors,
broadcasts over any leading batch shape and never loops over environments.

Escape Room ER(N, M) (Yang et al., 2020; docs/SCIENCE.md §1)
------------------------------------------------------------

======================  ===============================================================
positions               0 = lever, 1 = start, 2 = door
actions                 0, 1, 2 = "go to" that position (the move is immediate)
door                    open iff at least M agents chose the lever *on this step*
reward of agent i       +10 if the door is open and a_i = 2; else 0 if a_i = pos_i
                        (stayed); else -1 (moved)
terminated              door open and some agent is now at the door
observation of agent i  [onehot3(pos_i), onehot3(pos_j) for j != i, total_given_i[j] for
                        j != i], length 4N - 1
======================  ===============================================================

Iterated Prisoner's Dilemma (memory-1, LOLA reference; docs/SCIENCE.md §2)
--------------------------------------------------------------------------

=========  ===========  ===========
row/col    C            D
=========  ===========  ===========
C          (-1, -1)     (-3, 0)
D          (0, -3)      (-2, -2)
=========  ===========  ===========

Actions 0 = cooperate, 1 = defect. State 4 at reset, afterwards ``2 * a_0 + a_1`` of the
previous step; both agents observe the one-hot of the state.

Examples:
    >>> import torch
    >>> from pimbot_rl.envs import rules
    >>> out = rules.escape_room_step(torch.tensor([[1, 1]]), torch.tensor([[0, 2]]), 1)
    >>> out.reward.tolist(), out.terminated.tolist()
    ([[-1.0, 10.0]], [True])
    >>> rules.escape_room_optimum(4, 2)
    18.0
"""

from __future__ import annotations

from typing import NamedTuple

import torch

LEVER, START, DOOR = 0, 1, 2
N_POSITIONS = 3
COOPERATE, DEFECT = 0, 1
IPD_N_STATES = 5
IPD_INITIAL_STATE = 4

REWARD_DOOR = 10.0
REWARD_MOVE = -1.0
REWARD_STAY = 0.0

#: IPD payoffs, indexed ``IPD_PAYOFF[a_0, a_1] -> (r_0, r_1)``.
IPD_PAYOFF = torch.tensor(
    [
        [[-1.0, -1.0], [-3.0, 0.0]],
        [[0.0, -3.0], [-2.0, -2.0]],
    ]
)


def validate_escape_room(n_agents: int, min_at_lever: int) -> None:
    """Raise :class:`ValueError` unless ER(``n_agents``, ``min_at_lever``) is a valid room.

    The rules: ``n_agents >= 2``, ``min_at_lever >= 1`` and ``min_at_lever < n_agents``.
    """
    if isinstance(n_agents, bool) or not isinstance(n_agents, int):
        raise ValueError(f"n_agents must be an int, got {n_agents!r}")
    if isinstance(min_at_lever, bool) or not isinstance(min_at_lever, int):
        raise ValueError(f"min_at_lever must be an int, got {min_at_lever!r}")
    if n_agents < 2:
        raise ValueError(f"n_agents must be >= 2 (Escape Room needs a lever and a door), got {n_agents}")
    if min_at_lever < 1:
        raise ValueError(f"min_at_lever must be >= 1, got {min_at_lever}")
    if min_at_lever >= n_agents:
        raise ValueError(
            f"min_at_lever must be < n_agents (someone has to go through the door), "
            f"got min_at_lever={min_at_lever} with n_agents={n_agents}"
        )


class EscapeRoomOutcome(NamedTuple):
    """The result of one Escape Room step for a batch of rooms (shapes for batch ``*B``)."""

    reward: torch.Tensor
    """``[*B, N]`` float — extrinsic reward of every agent."""
    position: torch.Tensor
    """``[*B, N]`` int64 — positions after the step (the executed moves)."""
    door_open: torch.Tensor
    """``[*B]`` bool — at least M agents chose the lever on this step."""
    terminated: torch.Tensor
    """``[*B]`` bool — the door was open and some agent is now at the door."""


def escape_room_door_open(action: torch.Tensor, min_at_lever: int | torch.Tensor) -> torch.Tensor:
    """``[*B]`` bool: the door opens iff at least ``min_at_lever`` agents chose the lever.

    ``min_at_lever`` is an int, or an int tensor that broadcasts with ``[*B]`` (one M per room).
    """
    return (action == LEVER).sum(-1) >= min_at_lever


def escape_room_step(
    position: torch.Tensor, action: torch.Tensor, min_at_lever: int | torch.Tensor
) -> EscapeRoomOutcome:
    """Apply one joint move of ER(N, M).

    Args:
        position: ``[*B, N]`` int64 positions before the step.
        action: ``[*B, N]`` int64 targets in {0, 1, 2} — for the abstract room the chosen
            actions, for the robot room the zones the robots actually reached.
        min_at_lever: M (an int, or one per room: see :func:`escape_room_door_open`).

    Returns:
        An :class:`EscapeRoomOutcome`.
    """
    door_open = escape_room_door_open(action, min_at_lever)
    at_door = action == DOOR
    exits = door_open.unsqueeze(-1) & at_door
    stayed = (action == position).to(torch.float32)
    reward = stayed.mul_(REWARD_STAY - REWARD_MOVE).add_(REWARD_MOVE).masked_fill_(exits, REWARD_DOOR)
    terminated = exits.any(-1)
    return EscapeRoomOutcome(reward, action, door_open, terminated)


_INDEX_CACHE: dict[tuple, torch.Tensor] = {}


def _cached(name: str, n: int, device, build) -> torch.Tensor:
    key = (name, n, str(device))
    value = _INDEX_CACHE.get(key)
    if value is None:
        # cached tensors must be ordinary ones even when first built inside inference mode (the
        # trainer's rollouts), or a later autograd op saving them for backward would fail
        with torch.inference_mode(False):
            value = build()
        _INDEX_CACHE[key] = value
    return value


def others_index(n_agents: int, device: torch.device | str | None = None) -> torch.Tensor:
    """``[N, N-1]`` int64: row i lists the other agents ``j != i`` in increasing order (cached)."""

    def build():
        full = torch.arange(n_agents, device=device).expand(n_agents, n_agents)
        mask = ~torch.eye(n_agents, dtype=torch.bool, device=device)
        return full[mask].view(n_agents, n_agents - 1)

    return _cached("others", n_agents, device, build)


def _observation_index(n_agents: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat gather indices building every agent's observation from the joint state."""

    def build_pos():
        order = torch.cat([torch.arange(n_agents).unsqueeze(-1), others_index(n_agents)], dim=-1)
        idx = order.unsqueeze(-1) * N_POSITIONS + torch.arange(N_POSITIONS)
        return idx.flatten(-2).to(device)  # [N, 3N]

    def build_given():
        return (torch.arange(n_agents).unsqueeze(-1) * n_agents + others_index(n_agents)).to(device)

    return (
        _cached("obs_pos", n_agents, device, build_pos),
        _cached("obs_given", n_agents, device, build_given),
    )


def escape_room_observation(position: torch.Tensor, total_given: torch.Tensor) -> torch.Tensor:
    """Build the observation of every agent (docs/SCIENCE.md §1.2).

    Args:
        position: ``[*B, N]`` int64.
        total_given: ``[*B, N, N]`` float running totals, row = giver.

    Returns:
        ``[*B, N, 4N - 1]`` float:
        ``[onehot3(pos_i), onehot3(pos_j) for j != i, total_given[i, j] for j != i]``.
    """
    n = position.shape[-1]
    pos_idx, given_idx = _observation_index(n, position.device)
    onehot = torch.nn.functional.one_hot(position, N_POSITIONS).to(total_given.dtype).flatten(-2)
    given = total_given.flatten(-2)
    return torch.cat([onehot[..., pos_idx], given[..., given_idx]], dim=-1)


def escape_room_obs_dim(n_agents: int) -> int:
    """Length of an Escape Room observation: ``4N - 1``."""
    return 4 * n_agents - 1


def escape_room_optimum(n_agents: int, min_at_lever: int) -> float:
    """Global optimum of the collective extrinsic return of ER(N, M) from the start state.

    M agents go to the lever (-1 each) and the other N - M go through the door (+10 each)
    on the first step: ER(2,1) = 9, ER(3,2) = 8, ER(4,2) = 18, ER(4,3) = 7.
    """
    validate_escape_room(n_agents, min_at_lever)
    return float(min_at_lever * REWARD_MOVE + (n_agents - min_at_lever) * REWARD_DOOR)


def escape_room_optimum_without(n_agents: int, min_at_lever: int, n_idle: int = 1) -> float:
    """Best collective return when ``n_idle`` agents never move (they stay at the start).

    The remaining ``N - n_idle`` agents must still open the door (M of them at the lever)
    and send at least one through it; if they cannot, the best they can do is stay (0).
    ER(4,2) without one agent: 8. ER(2,1) or ER(4,3) without one agent: 0.
    """
    validate_escape_room(n_agents, min_at_lever)
    active = n_agents - n_idle
    if active - min_at_lever < 1:
        return 0.0
    return float(min_at_lever * REWARD_MOVE + (active - min_at_lever) * REWARD_DOOR)


def is_redundant(n_agents: int, min_at_lever: int) -> bool:
    """True if ER(N, M) can still be solved without any single agent (``N - M >= 2``)."""
    validate_escape_room(n_agents, min_at_lever)
    return n_agents - min_at_lever >= 2


def escape_room_success(terminated: torch.Tensor) -> torch.Tensor:
    """An episode is a success iff it ended through the door (not by the step limit)."""
    return terminated.bool()


def ipd_step(action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One IPD round.

    Args:
        action: ``[*B, 2]`` int64 in {0 (cooperate), 1 (defect)}.

    Returns:
        ``(reward [*B, 2] float, state [*B] int64)`` where ``state = 2 * a_0 + a_1``.
    """
    payoff = IPD_PAYOFF.to(action.device)
    reward = payoff[action[..., 0], action[..., 1]]
    state = 2 * action[..., 0] + action[..., 1]
    return reward, state


def ipd_observation(state: torch.Tensor, n_agents: int = 2, dtype=torch.float32) -> torch.Tensor:
    """``[*B, 2, 5]`` one-hot of the memory-1 state, identical for both agents."""
    onehot = torch.nn.functional.one_hot(state, IPD_N_STATES).to(dtype)
    return onehot.unsqueeze(-2).expand(*state.shape, n_agents, IPD_N_STATES)


def ipd_optimum_per_step() -> float:
    """Best collective per-step IPD reward (mutual cooperation): -2."""
    return float(IPD_PAYOFF.sum(-1).max())


def incentive_received(incentive: torch.Tensor) -> torch.Tensor:
    """``[*B, N, 1]``: what each agent receives.

    Column sums of ``[*B, N, N]`` without the diagonal.
    """
    return off_diagonal(incentive).sum(-2).unsqueeze(-1)


def incentive_given(incentive: torch.Tensor) -> torch.Tensor:
    """``[*B, N, 1]``: what each agent gives — row sums of ``[*B, N, N]`` without the diagonal."""
    return off_diagonal(incentive).sum(-1, keepdim=True)


def off_diagonal(incentive: torch.Tensor) -> torch.Tensor:
    """Zero the diagonal (an agent's incentive to itself is ignored everywhere)."""
    n = incentive.shape[-1]
    eye = _cached("eye", n, incentive.device, lambda: torch.eye(n, dtype=torch.bool, device=incentive.device))
    return incentive.masked_fill(eye, 0.0)
