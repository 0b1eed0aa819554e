"""Networks of pimbot_rl agents and the interfaces the objectives need from them.

The networks are independent per agent and per seed; :mod:`pimbot_rl.modules.interfaces` says what
the objectives need from a network.
"""

from __future__ import annotations

from pimbot_rl.modules.interfaces import FirstOrderPolicy, FunctionalIncentive, FunctionalPolicy
from pimbot_rl.modules.lio import (
    IncentiveNet,
    LIOActor,
    PolicyNet,
    make_actor,
    make_incentive_module,
    make_lio_policy,
    mixture_probs,
    others_actions_onehot,
)
from pimbot_rl.modules.mlp import AgentMLP, agent_mlp

__all__ = [
    "AgentMLP",
    "FirstOrderPolicy",
    "FunctionalIncentive",
    "FunctionalPolicy",
    "IncentiveNet",
    "LIOActor",
    "PolicyNet",
    "agent_mlp",
    "make_actor",
    "make_incentive_module",
    "make_lio_policy",
    "mixture_probs",
    "others_actions_onehot",
]
