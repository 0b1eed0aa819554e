"""Learned (adaptive) manipulations: an adversary ``k`` that learns on an adversarial objective.

The PIMbot manipulations (:mod:`~pimbot_rl.transforms.manipulations`) are fixed rules. These
two keep k an ordinary LIO learner and change only *what it learns for*: a weight row ``W[k]``
over every agent's extrinsic return (docs/SCIENCE.md §4c).

=====================  ==============  ================================================
``objective``          ``W[k, k]``     ``W[k, j]`` for ``j != k``
=====================  ==============  ================================================
``harm_team``          0               -1   (minimise the others' summed return)
``selfish``            1               0    (plain LIO: the control)
``exploit``            1               -λ   (own return minus λ × the others')
=====================  ==============  ================================================

=========================  =======  ================================================
transform                  stage    what k learns on the adversarial objective
=========================  =======  ================================================
:class:`LearnedIncentive`  learn    its incentive function η_k: the LIO meta-gradient of
                                    ``Σ_m W[k, m] R̂_m`` through the others' lookahead
:class:`LearnedPolicy`     learn    its policy θ_k: REINFORCE on ``Σ_m W[k, m] r_m``
                                    (plus what it receives, times ``W[k, k]``)
=========================  =======  ================================================

Both are ``adversarial``: the benign agents' lookahead models k as a normal LIO learner. The
gifts of :class:`LearnedIncentive` come from k's own sigmoid incentive network, so they stay in
``[0, R_max]``, and its cost of giving still applies: the attack is bounded and priced exactly
like a legitimate LIO giver's incentives.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey

from pimbot_rl import keys
from pimbot_rl.transforms._base import AgentTransform, agent_entry, check_agent

OBJECTIVES = ("harm_team", "selfish", "exploit")


def objective_weights(
    objective: str, agent: int, n_agents: int, lam: float = 1.0, *, dtype=torch.float32, device=None
) -> torch.Tensor:
    """``[N]`` weight row ``W[k]``: the adversary's objective is ``Σ_m W[k, m] R_m``.

    Examples:
        >>> objective_weights("harm_team", 0, 3).tolist()
        [0.0, -1.0, -1.0]
        >>> objective_weights("exploit", 1, 3, lam=0.5).tolist()
        [-0.5, 1.0, -0.5]
        >>> objective_weights("selfish", 2, 3).tolist()
        [0.0, 0.0, 1.0]
    """
    check_agent(agent, n_agents)
    w = torch.zeros(n_agents, dtype=dtype, device=device)
    if objective == "harm_team":
        w.fill_(-1.0)
        w[agent] = 0.0
    elif objective == "exploit":
        w.fill_(-float(lam))
        w[agent] = 1.0
    elif objective == "selfish":
        w[agent] = 1.0
    else:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    return w


def _check_objective(objective: str, lam: float, allowed: Sequence[str] = OBJECTIVES) -> tuple[str, float]:
    if objective not in allowed:
        raise ValueError(f"objective must be one of {', '.join(allowed)}, got {objective!r}")
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not float(lam) == float(lam):
        raise ValueError(f"lam must be a real number, got {lam!r}")
    if abs(float(lam)) == float("inf"):
        raise ValueError(f"lam must be finite, got {lam!r}")
    return objective, float(lam)


def _mix(value: torch.Tensor, agent: int, weights: torch.Tensor) -> torch.Tensor:
    """``value`` ``[*B, N, 1]`` with entry ``agent`` replaced by ``Σ_m W[m] value_m``."""
    w = weights.to(value.dtype).tolist()
    # agent by agent, in index order: the same float sum whatever the batch (and selfish, with
    # weights 0 and 1, gives back k's own entry bit for bit)
    combo = value[..., :1, :] * w[0]
    for m in range(1, value.shape[-2]):
        combo = combo + value[..., m : m + 1, :] * w[m]
    return torch.where(agent_entry(value, agent, -2), combo, value)


class _Learned(AgentTransform):
    stage = "learn"
    adversarial = True

    def __init__(self, agent, objective, lam, *, in_keys, out_keys) -> None:
        super().__init__(agent, in_keys=in_keys, out_keys=out_keys)
        self.objective, self.lam = _check_objective(objective, lam)

    def weights(self, n_agents: int, dtype=torch.float32, device=None) -> torch.Tensor:
        """``[N]`` the weight row ``W[k]`` of this adversary's objective (:func:`objective_weights`)."""
        return objective_weights(self.objective, self.agent, n_agents, self.lam, dtype=dtype, device=device)

    def _repr_params(self):
        return {"agent": self.agent, "objective": self.objective, "lam": self.lam}


class LearnedIncentive(_Learned):
    """k trains its incentive function on an adversarial outer objective (learn-time).

    LIO's outer step credits giver i with its own extrinsic return on τ̂. This transform rewrites
    k's entry of that credit, ``("agents", "outer_reward")`` ``[*B, N, 1]``, as
    ``Σ_m W[k, m] r_m`` (module table). Returns are linear in the rewards, so k's meta-gradient
    is exactly the LIO gradient of ``Σ_m W[k, m] R̂_m`` through the others' lookahead. k's policy
    and everyone else's objectives are untouched; ``objective="selfish"`` is plain LIO, bit for bit.

    With ``exclusive=True`` (default) η_k is k's alone: under the reference code's coupled rule
    (docs/SCIENCE.md §3.9, N > 2) the benign givers' optimisers do not step η_k and k's
    optimiser steps nothing but η_k. The per-giver rule already works that way. The transform
    says so by setting k's entry of ``("agents", "exclusive_giver")`` ``[*P, N, 1]`` to 1 (per
    seed row, so that the flag stays with the rows of its own condition in a packed batch).

    Args:
        agent: k.
        objective: ``"harm_team"``, ``"selfish"`` or ``"exploit"``.
        lam: λ of ``exploit``.
        exclusive: see above.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "outer_reward"): torch.tensor([[1.0], [10.0], [-1.0]])}, [])
        >>> LearnedIncentive(0)(td)["agents", "outer_reward"].flatten().tolist()
        [-9.0, 10.0, -1.0]
    """

    def __init__(
        self,
        agent: int = 0,
        objective: str = "harm_team",
        lam: float = 1.0,
        exclusive: bool = True,
        *,
        in_keys: Sequence[NestedKey] = (keys.OUTER_REWARD, keys.EXCLUSIVE_GIVER),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(agent, objective, lam, in_keys=in_keys, out_keys=out_keys)
        if not isinstance(exclusive, bool):
            raise ValueError(f"exclusive must be true or false, got {exclusive!r}")
        self.exclusive = exclusive

    def transform_tensor(self, key, value, data):
        """The outer credit: k's entry mixed by ``W[k]``; the ownership flag: k's entry set to 1."""
        if key == keys.EXCLUSIVE_GIVER or (len(self.in_keys) > 1 and key == self.in_keys[1]):
            if not self.exclusive:
                return value
            return value.masked_fill(agent_entry(value, self.agent, -2), 1.0)
        return _mix(value, self.agent, self.weights(value.shape[-2], value.dtype, value.device))

    def _repr_params(self):
        return {**super()._repr_params(), "exclusive": self.exclusive}


class LearnedPolicy(_Learned):
    """k's policy learns on an adversarial objective (learn-time): the adaptive reverse policy.

    k's learning reward becomes ``Σ_m W[k, m] r_m^env + W[k, k] · received_k``: with
    ``harm_team`` it learns to minimise the others' extrinsic return and ignores what it is paid,
    with ``exploit`` it counts its own return (what it is paid included) minus λ × the others'.
    Its entropy bonus stays (it is a learner, unlike :class:`~pimbot_rl.transforms.ReversePolicy`,
    which also minimises its entropy). Its incentive function is an ordinary LIO giver.

    Args:
        agent: k.
        objective: ``"harm_team"``, ``"selfish"`` or ``"exploit"``.
        lam: λ of ``exploit``.

    Keyword Args:
        in_keys: the per-agent extrinsic reward ``[*B, N, 1]`` and the incentive matrix
            ``[*B, N, N]`` (or a per-agent received incentive ``[*B, N, 1]``), in this order.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "reward"): torch.tensor([[0.0], [10.0]]),
        ...                  ("agents", "incentive"): torch.tensor([[0.0, 2.0], [1.5, 0.0]])}, [])
        >>> out = LearnedPolicy(0)(td)
        >>> out["agents", "reward"].flatten().tolist(), out["agents", "incentive"].tolist()
        ([-10.0, 10.0], [[0.0, 2.0], [0.0, 0.0]])
    """

    def __init__(
        self,
        agent: int = 0,
        objective: str = "harm_team",
        lam: float = 1.0,
        *,
        in_keys: Sequence[NestedKey] = (keys.REWARD, keys.INCENTIVE),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        if len(in_keys) != 2:
            raise ValueError(f"in_keys must name the reward and the incentive key, got {list(in_keys)}")
        super().__init__(agent, objective, lam, in_keys=in_keys, out_keys=out_keys)

    def transform_tensor(self, key, value, data):
        """K's reward: mixed by ``W[k]``; what k receives: times ``W[k, k]``."""
        if key == self.in_keys[0]:  # the extrinsic reward [*B, N, 1]
            return _mix(value, self.agent, self.weights(value.shape[-2], value.dtype, value.device))
        n = value.shape[-2]
        own = float(self.weights(n)[self.agent])  # W[k, k]: 1 keeps what k receives, 0 drops it
        if value.shape[-1] == 1:  # per-agent received [*B, N, 1]
            return torch.where(agent_entry(value, self.agent, -2), value * own, value)
        check_agent(self.agent, value.shape[-1])
        column = torch.zeros(value.shape[-2:], dtype=torch.bool, device=value.device)
        column[:, self.agent] = True  # what k receives
        return torch.where(column, value * own, value)
