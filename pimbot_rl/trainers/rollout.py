"""The trainer's batched rollout: drive a game core directly, record a TorchRL-layout batch.

``env.rollout`` costs hundreds of microseconds of tensordict bookkeeping per step, which
dominates at LIO's sizes (a 5-step episode of 2 agents). The trainer therefore steps the
env's :class:`~pimbot_rl.envs.GameCore` — the very functions the TorchRL env calls — and
builds one tensordict per rollout, laid out exactly like ``env.rollout`` output
(``[*B, T]`` with the usual keys), so the LossModules and transforms see standard data.

Episodes never auto-reset inside a rollout: every row is one episode from its start, steps
after it terminated are marked invalid (``"valid"``) and the rollout stops early once every
episode of the batch has ended.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.envs.common import GameCore
from pimbot_rl.modules.lio import IncentiveNet, PolicyNet
from pimbot_rl.rng import SeedStreams, sample_categorical
from pimbot_rl.transforms.act import ActPipeline


@torch.no_grad()
def rollout(
    core: GameCore,
    policy: PolicyNet,
    incentive: IncentiveNet | None,
    batch_shape: Sequence[int],
    streams: SeedStreams,
    *,
    epsilon: float | torch.Tensor,
    act_transforms: Sequence = (),
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    record_incentive: bool = True,
    record_extras: Sequence | None = None,
    policy_params: Sequence[torch.Tensor] | None = None,
) -> TensorDict:
    """Collect one episode in every element of ``batch_shape`` (``(n_seeds, episodes)``).

    Args:
        core: the game dynamics.
        policy: the (per-seed) policy network; sampled from ``π_ε`` with ``epsilon``.
        incentive: the incentive network, or ``None`` (PG baseline: nobody gives).
        batch_shape: ``(S, E)``; ``S`` must equal the seed dim of the networks and of
            ``streams``.
        streams: per-seed random streams (one draw per step).
        epsilon: exploration ε of the policy mixture: a number, or one per seed row (``[S]``).
        act_transforms: act-time manipulations (bypass, fake incentive, ...), applied to the
            move and incentive before the env sees them; what they produce is what is recorded.
            Those that rewrite the move run before the incentive function (which sees the
            executed joint action), the others after it.
        generator: torch generator for cores that randomise their start state.
        device: where the state and the recorded tensors live.
        policy_params: act with these policy parameters instead of the module's own (θ̂).
        record_extras: which of the core's extra outputs to record (default: all).
        record_incentive: compute and record the incentives sent (``False`` skips the incentive
            network entirely; everyone then gives zero, which only makes sense when the
            observations do not depend on incentives).

    Returns:
        A tensordict ``[S, E, T']`` (``T' <= max_steps``) with ``("agents", "observation" |
        "action" | "incentive")`` (``"intended_action"`` too under a move manipulation), ``("next", "agents", "reward")``, ``("next", "done" |
        "terminated" | "truncated")``, ``"valid"`` and the core's extras under ``"next"``.
    """
    batch_shape = torch.Size(batch_shape)
    n = core.n_agents
    device = torch.device(device)
    state = core.reset(None, None, device, generator, batch_shape)
    alive = torch.ones(batch_shape, dtype=torch.bool, device=device)
    act_probs = policy.prepared(policy_params, epsilon)
    # incentives only matter while acting if the observations show them or a manipulation
    # rewrites them; otherwise (IPD training rollouts) they are not computed at all
    give = incentive.prepared() if incentive is not None and record_incentive else None
    steps: dict[str, list[torch.Tensor]] = {
        k: [] for k in ("obs", "action", "inc", "reward", "valid", "term")
    }
    extras: dict = {}
    intended: list[torch.Tensor] = []
    # one draw per rollout (not per step): a seed's stream must not depend on when the other
    # seeds' episodes end, which decides how many steps this batch runs
    u_all = streams.uniform((core.max_steps, *batch_shape[1:], n))
    # the act step (sample -> move manipulations -> incentives on the executed joint action ->
    # gift manipulations) is the one of pimbot_rl.transforms.act, shared with every acting path
    act = ActPipeline(act_transforms)
    # stochastic transforms draw once per step: they must see every step whatever the other
    # seeds do, so the rollout then never stops early
    stop_early = not act.stochastic
    # the stepping runs in inference mode (cheaper dispatch); the stacking below happens outside it,
    # so the returned tensors are ordinary ones the losses can differentiate through
    with torch.inference_mode():
        for t in range(core.max_steps):
            obs = core.observe(state)
            step = act(obs, lambda o: sample_categorical(act_probs(o), u_all[:, t]), give)  # noqa: B023
            action, inc = step.action, step.incentive
            if act.move:  # the sampled moves, recorded whenever a move manipulation may rewrite them
                intended.append(action if step.intended is None else step.intended)
            # (rows whose episode has ended are masked out below: a costly core may skip them)
            state, out = core.step_live(state, action, inc, alive)
            steps["obs"].append(obs)
            steps["action"].append(action)
            steps["inc"].append(inc)
            steps["reward"].append(out.reward)
            steps["valid"].append(alive)
            steps["term"].append(out.terminated & alive)
            for key, value in out.extras.items():
                if record_extras is None or key in record_extras:
                    extras.setdefault(key, []).append(value)
            alive = alive & ~out.terminated
            if stop_early and not bool(alive.any()):
                break

    t_len = len(steps["obs"])
    stack = lambda xs: torch.stack(xs, dim=len(batch_shape))  # noqa: E731
    valid = stack(steps["valid"])
    terminated = stack(steps["term"]).unsqueeze(-1)
    truncated = torch.zeros_like(terminated)
    if t_len == core.max_steps:
        truncated[..., -1, :] = valid[..., -1:] & ~terminated[..., -1, :]
    done = terminated | truncated
    full = (*batch_shape, t_len)
    agents = {
        "observation": stack(steps["obs"]),
        "action": stack(steps["action"]),
    }
    if record_incentive:
        agents["incentive"] = stack(steps["inc"])
    if intended:
        agents["intended_action"] = stack(intended)
    next_agents = {"reward": stack(steps["reward"]).unsqueeze(-1)}
    next_root: dict = {}
    for key, values in extras.items():
        if isinstance(key, tuple):
            next_agents[key[1]] = stack(values)
        else:
            next_root[key] = stack(values)
    if record_incentive:
        inc_all = agents["incentive"]
        next_agents["incentive_received"] = rules.incentive_received(inc_all)
        next_agents["incentive_given"] = rules.incentive_given(inc_all)
    # (every level names the device: a nested tensordict without one is moved to it one by one)
    return TensorDict(
        {
            keys.AGENTS: TensorDict(agents, batch_size=(*full, n), device=device),
            "valid": valid,
            "next": TensorDict(
                {
                    keys.AGENTS: TensorDict(next_agents, batch_size=(*full, n), device=device),
                    keys.DONE: done,
                    keys.TERMINATED: terminated,
                    keys.TRUNCATED: truncated,
                    **next_root,
                },
                batch_size=full,
                device=device,
            ),
        },
        batch_size=full,
        device=device,
    )
