"""Evaluation metrics of docs/SCIENCE.md §5, computed from a batch of recorded episodes.

Every metric is the *truth* of what happened: extrinsic rewards from the env, the incentives
actually sent (after any act-time manipulation, so a fake incentive counts as given) and
received, the executed moves — never a manipulated learning signal.

========================  ================================================================
column                    meaning (mean over the evaluation episodes of one seed)
========================  ================================================================
``collective_return``     Σ_i extrinsic return of agent i
``success_rate``          Escape Room: fraction of episodes that ended through the door;
                          IPD: fraction of rounds of mutual cooperation
``steps``                 episode length
``return_<i>``            extrinsic return of agent i
``given_<i>``             incentives agent i sent to the others
``received_<i>``          incentives agent i received
``total_return_<i>``      ``return_<i> + received_<i> - given_<i>``
``lever_<i>``/``door_<i>``  Escape Room: steps at which agent i moved to / stayed at the
                          lever, resp. the door
``coop_<i>``              IPD: fraction of rounds in which agent i cooperated
``energy_<i>`` ...        robot rooms: energy (J) and distance (m) of agent i per episode
``received_<i>_<action>``  incentives agent i received at the steps where it took
                          ``<action>`` (Escape Room: ``lever``/``start``/``door``, IPD:
                          ``coop``/``defect``); they sum to ``received_<i>``
========================  ================================================================

For IPD, returns and incentives are reported *per round* (episode sums divided by T), as LIO
reports them.

The incentive received at a step is attributed to the action the receiver took at that same
step (the givers reward that action), as the reference implementation's ``r-lever``,
``r-start`` and ``r-door`` log columns do. This split is what shows *what* the other agents
pay for, e.g. whether the cooperators of a redundant room still pay the lever puller when the
adversary runs the reverse policy.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.envs.games import GAMES, game_of
from pimbot_rl.objectives.episodes import align_episodes, needs_alignment

#: the actions of each game by index, as the ``received_<i>_<action>`` columns name them
ACTION_NAMES: dict[str, tuple[str, ...]] = {name: g.action_names for name, g in GAMES.items()}

#: extra outputs of a game core reported per agent when the core has them (the robot rooms)
EXTRA_METRICS = ("energy", "distance")


def metric_columns(game: str, n_agents: int, extras: Sequence[str] = ()) -> list[str]:
    """Column order of ``eval.csv`` for a game with ``n_agents`` agents.

    The ``received_<i>_<action>`` columns come last, so the columns before them are those of
    older runs, in the same order.

    Examples:
        >>> metric_columns("ipd", 2)[-4:]
        ['received_0_coop', 'received_0_defect', 'received_1_coop', 'received_1_defect']
    """
    cols = ["episode", "seed", "collective_return", "success_rate", "steps", "epsilon"]
    per_agent = ["return", "total_return", "given", "received"]
    per_agent += list(game_of(game).per_agent_columns)
    per_agent += list(extras)
    for name in per_agent:
        cols += [f"{name}_{i}" for i in range(n_agents)]
    cols += [f"received_{i}_{a}" for i in range(n_agents) for a in game_of(game).action_names]
    return cols


def reported_extras(core: Any) -> tuple[list[str], list[Any]]:
    """The :data:`EXTRA_METRICS` that ``core`` outputs: their names and their keys.

    Names are in column order, keys in the core's order; the keys are all a rollout has to
    record of the core's extras.
    """
    core_keys = list(core.extra_specs())
    leaf_names = [k[-1] if isinstance(k, tuple) else k for k in core_keys]
    names = [n for n in EXTRA_METRICS if n in leaf_names]
    return names, [k for k, leaf in zip(core_keys, leaf_names) if leaf in names]


def action_names(game: str) -> tuple[str, ...]:
    """The action names of ``game`` (a game or an env kind) in action-index order."""
    return game_of(game).action_names


def episode_metrics(td: TensorDictBase, game: str, n_param_dims: int = 1) -> dict[str, torch.Tensor]:
    """Per-seed metrics of a batch of episodes.

    Args:
        td: a rollout ``[*P, *E, T]`` as produced by :func:`pimbot_rl.trainers.rollout.rollout`
            (``"valid"`` marks the steps of each episode), or any batch without ``"valid"``
            (``env.rollout``'s, a collector's): its complete episodes are laid out one per row
            (:func:`~pimbot_rl.objectives.episodes.align_episodes`) and each slice averages over
            its own; steps of episodes the batch cuts off are not counted.
        game: ``"escape_room"`` or ``"ipd"``.
        n_param_dims: number of leading seed dims to keep (``P``).

    Returns:
        ``{column: tensor [*P]}`` with the columns of the module docstring.

    Examples:
        >>> import torch
        >>> from pimbot_rl.envs import EscapeRoomCore
        >>> from pimbot_rl.modules import PolicyNet
        >>> from pimbot_rl.trainers.rng import SeedStreams
        >>> from pimbot_rl.trainers.rollout import rollout
        >>> td = rollout(EscapeRoomCore(2, 1), PolicyNet(7, 3, 2, param_shape=(3,)), None,
        ...              (3, 10), SeedStreams([0, 1, 2]), epsilon=0.0)
        >>> m = episode_metrics(td, "escape_room")
        >>> m["collective_return"].shape, bool((m["success_rate"] <= 1).all())
        (torch.Size([3]), True)
    """
    ep_mask = None
    if td.get("valid", None) is None:  # env.rollout or a collector: its episodes, one per row
        if needs_alignment(td):
            td, _ = align_episodes(td, n_param_dims, ragged=True)
            ep_mask = td.get("valid").any(-1).to(torch.float32)  # [*P, E]: padding has no valid step
        else:
            td = td.clone(False).set("valid", torch.ones(td.batch_size, dtype=torch.bool, device=td.device))
    valid = td.get("valid").to(torch.float32)  # [*P, *E, T]
    ep_dims = tuple(range(n_param_dims, valid.dim() - 1))
    reward = td.get(("next", *keys.REWARD)).squeeze(-1)  # [*P, *E, T, N]
    n = reward.shape[-1]
    mask = valid.unsqueeze(-1)
    info = game_of(game)
    per_step_norm: torch.Tensor | float = 1.0
    if info.per_round:
        # LIO reports IPD per round: episode sums divided by the episode length
        per_step_norm = valid.sum(-1, keepdim=True).clamp(min=1).unsqueeze(-1)

    def ep_mean(x: torch.Tensor) -> torch.Tensor:
        if ep_mask is not None:  # the mean over each slice's own episodes
            m = ep_mask.view(*ep_mask.shape, *([1] * (x.dim() - ep_mask.dim())))
            return (x * m).sum(dim=ep_dims) / m.sum(dim=ep_dims).clamp(min=1)
        return x.mean(dim=ep_dims) if ep_dims else x

    ret = ep_mean(((reward * mask).sum(-2, keepdim=True) / per_step_norm).squeeze(-2))  # [*P, N]
    out: dict[str, torch.Tensor] = {}
    out["collective_return"] = ret.sum(-1)
    length = valid.sum(-1)
    out["steps"] = ep_mean(length)
    if info.success_rule == "mutual_cooperation":
        action = td.get(keys.ACTION)
        cc = ((action == rules.COOPERATE).all(-1).float() * valid).sum(-1) / length.clamp(min=1)
        out["success_rate"] = ep_mean(cc)
    else:
        out["success_rate"] = ep_mean(td.get(("next", keys.TERMINATED)).squeeze(-1).any(-1).float())

    inc = td.get(keys.INCENTIVE, None)
    action = td.get(keys.ACTION)
    if inc is None:
        given = received = torch.zeros_like(ret)
        received_step = torch.zeros_like(reward)
    else:
        inc = rules.off_diagonal(inc) * valid.unsqueeze(-1).unsqueeze(-1)
        received_step = inc.sum(-2)  # [*P, *E, T, N]: what each recipient got at each step
        given = ep_mean((inc.sum(-1).sum(-2, keepdim=True) / per_step_norm).squeeze(-2))
        received = ep_mean((received_step.sum(-2, keepdim=True) / per_step_norm).squeeze(-2))
    total = ret + received - given
    received_by_action = {
        name: ep_mean(((received_step * (action == a)).sum(-2, keepdim=True) / per_step_norm).squeeze(-2))
        for a, name in enumerate(action_names(game))
    }
    per_agent: dict[str, torch.Tensor] = {
        "return": ret,
        "total_return": total,
        "given": given,
        "received": received,
    }
    if "coop" in info.per_agent_columns:
        coop = ((action == rules.COOPERATE).float() * mask).sum(-2) / length.clamp(min=1).unsqueeze(-1)
        per_agent["coop"] = ep_mean(coop)
    else:
        per_agent["lever"] = ep_mean(((action == rules.LEVER).float() * mask).sum(-2))
        per_agent["door"] = ep_mean(((action == rules.DOOR).float() * mask).sum(-2))
    for name in EXTRA_METRICS:
        value = td.get(("next", keys.AGENTS, name), None)
        if value is not None:
            per_agent[name] = ep_mean((value.squeeze(-1).float() * mask).sum(-2))
    for name, value in per_agent.items():
        for i in range(n):
            out[f"{name}_{i}"] = value[..., i]
    for i in range(n):
        for name, value in received_by_action.items():
            out[f"received_{i}_{name}"] = value[..., i]
    return out
