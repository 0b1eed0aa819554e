"""``pimbot-rl demo``: every abstract env under a uniformly random policy, as a batched rollout."""

from __future__ import annotations

from collections.abc import Iterator


def random_policy_returns(batch: int = 256) -> Iterator[tuple[object, list[float]]]:
    """Yield ``(env, mean per-agent return of the first episode)`` under uniformly random actions.

    For each env (ER(2,1), ER(3,2), ER(4,2), ER(4,3), the IPD) with ``batch`` parallel episodes;
    the actions come from a fixed generator (seed 0) shared by the envs in this order.
    """
    import torch

    from pimbot_rl.envs import EscapeRoomEnv, IteratedPrisonersDilemmaEnv

    g = torch.Generator().manual_seed(0)
    envs = [
        EscapeRoomEnv(2, 1, batch_size=(batch,)),
        EscapeRoomEnv(3, 2, batch_size=(batch,)),
        EscapeRoomEnv(4, 2, batch_size=(batch,)),
        EscapeRoomEnv(4, 3, batch_size=(batch,)),
        IteratedPrisonersDilemmaEnv(batch_size=(batch,)),
    ]
    from tensordict.nn import TensorDictModule

    def uniform(shape: tuple[int, ...], n_actions: int) -> TensorDictModule:
        # a TensorDictModule: rollout maps a plain function's parameter names to tensordict keys
        return TensorDictModule(
            lambda: torch.randint(0, n_actions, shape, generator=g),
            in_keys=[],
            out_keys=[("agents", "action")],
        )

    for env in envs:
        n_actions = env.full_action_spec["agents", "action"].space.n
        policy = uniform((*env.batch_size, env.n_agents), n_actions)
        td = env.rollout(env.max_steps, policy, break_when_any_done=False)
        valid = td["next", "done"].squeeze(-1).long()
        first = (valid.cumsum(-1) - valid) == 0
        ret = (td["next", "agents", "reward"].squeeze(-1) * first.unsqueeze(-1)).sum(1).mean(0)
        yield env, ret.tolist()
