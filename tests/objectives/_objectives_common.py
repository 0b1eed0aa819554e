"""Shared helpers of the objective tests: float64 rollouts of the real envs with random data."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from pimbot_rl.objectives.episodes import first_episode


def random_rollout(env, n_agents: int, n_actions: int, seed: int, n_steps: int = 5) -> TensorDict:
    """``env.rollout`` with uniformly random moves and incentives (seeded), cast to float64.

    Laid out as the trainer records it: the first episode of every row is ``valid``
    (:func:`~pimbot_rl.objectives.episodes.first_episode`).
    """
    g = torch.Generator().manual_seed(seed)

    def policy(td):
        td["agents", "action"] = torch.randint(0, n_actions, (*env.batch_size, n_agents), generator=g)
        td["agents", "incentive"] = torch.rand(*env.batch_size, n_agents, n_agents, generator=g)
        return td

    td = first_episode(env.rollout(n_steps, policy, break_when_any_done=False))
    return td.apply(lambda x: x.double() if x.is_floating_point() else x)
