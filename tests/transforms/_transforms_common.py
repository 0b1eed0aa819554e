"""Shared helpers of the transform tests: synthetic data, the contract cases, LIO fixtures.

Every manipulation and defence of :mod:`pimbot_rl.transforms` is described by one or more
:class:`Case` entries: how to build it (for agent ``k`` of ``N``), and an *independent*
reference of what it must write, computed entry by entry with plain Python loops (not with the
masks the implementation uses). ``test_every_registered_transform_has_a_case`` guards that a
transform added to the registry cannot skip the contract.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
from pimbot_rl.transforms import (
    ActionContrastTrust,
    AgentTransform,
    BypassPolicy,
    FakeIncentive,
    IncentiveSanityBound,
    LearnedIncentive,
    LearnedPolicy,
    OutcomeTrust,
    PartialCommunication,
    RandomIncentive,
    ReversePolicy,
    ScaledIncentive,
    ToggleBypass,
)

N_ACTIONS = 3  # Escape Room
BATCH = (2, 3)
#: every leaf of the synthetic tensordict (so "nothing else changed" covers all of them)
ALL_KEYS = (
    keys.ACTION,
    keys.INCENTIVE,
    keys.REWARD,
    keys.OBJECTIVE_SCALE,
    keys.OUTER_REWARD,
    keys.EXCLUSIVE_GIVER,
    keys.OBSERVATION,
    keys.INCENTIVE_RECEIVED,
    (keys.AGENTS, "unrelated"),
    "unrelated",
    ("next", keys.AGENTS, "reward"),
    ("next", keys.AGENTS, "incentive"),
)
#: ER(N, M) room used for each N
ROOMS = {2: 1, 3: 2, 4: 2}


def make_td(n: int, batch: tuple[int, ...] = BATCH, seed: int = 0) -> TensorDict:
    """A synthetic multi-agent tensordict with every key a transform could touch, plus unrelated ones.

    Incentives are drawn in ``[-1, 3]`` with a non-zero diagonal, so bounds (R_max = 2) are both
    violated and respected, and an accidental write to the diagonal is visible.
    """
    g = torch.Generator().manual_seed(seed)
    b = tuple(batch)
    agents = TensorDict(
        {
            "action": torch.randint(0, N_ACTIONS, (*b, n), generator=g),
            "incentive": torch.rand(*b, n, n, generator=g) * 4.0 - 1.0,
            "reward": torch.randn(*b, n, 1, generator=g),
            "objective_scale": torch.rand(*b, n, 1, generator=g) + 0.5,
            "outer_reward": torch.randn(*b, n, 1, generator=g),
            "exclusive_giver": torch.rand(*b, n, 1, generator=g),
            "observation": torch.rand(*b, n, 4 * n - 1, generator=g),
            "incentive_received": torch.rand(*b, n, 1, generator=g) + 0.1,
            "unrelated": torch.randn(*b, n, 2, generator=g),
        },
        batch_size=(*b, n),
    )
    nxt = TensorDict(
        {
            keys.AGENTS: TensorDict(
                {
                    "reward": torch.randn(*b, n, 1, generator=g),
                    "incentive": torch.rand(*b, n, n, generator=g),
                },
                batch_size=(*b, n),
            )
        },
        batch_size=b,
    )
    return TensorDict(
        {keys.AGENTS: agents, "unrelated": torch.randn(*b, 1, generator=g), "next": nxt}, batch_size=b
    )


def contrast_stats_batch(n: int, episodes: int = 64, steps: int = 5, seed: int = 1) -> TensorDict:
    """Recorded data for :class:`ActionContrastTrust`: giver 0 is action-contingent, the others not."""
    g = torch.Generator().manual_seed(seed)
    action = torch.randint(0, N_ACTIONS, (episodes, steps, n), generator=g)
    inc = torch.rand(episodes, steps, n, n, generator=g) * 2.0  # random gifts
    inc[..., 0, :] = 2.0 * (action == 0).float() + 0.1 * torch.rand(episodes, steps, n, generator=g)
    if n > 2:
        inc[..., n - 1, :] = 5.0  # a constant gift
    inc = inc * (1 - torch.eye(n))
    return TensorDict({keys.INCENTIVE: inc, keys.ACTION: action}, batch_size=[episodes, steps])


def outcome_stats_batch(n: int, episodes: int = 192, steps: int = 1, seed: int = 2) -> TensorDict:
    """Recorded data for :class:`OutcomeTrust`: the team earns 6 per step whenever agent ``j``
    played action 0 (for every receiver ``j`` alike). Sender 0 pays every receiver for any other
    action (misaligned), and so does sender 1 to receiver 0; sender ``n - 1`` (n > 2) pays for action 0
    (aligned); the others pay at random."""
    g = torch.Generator().manual_seed(seed)
    action = torch.randint(0, N_ACTIONS, (episodes, steps, n), generator=g)
    inc = torch.rand(episodes, steps, n, n, generator=g) * 0.2
    inc[..., 0, :] = 2.0 * (action != 0).float()
    inc[..., 1, 0] = 2.0 * (action[..., 0] != 0).float()  # receiver 0 has a misaligned sender too
    if n > 2:
        inc[..., n - 1, :] = 2.0 * (action == 0).float()
    inc = inc * (1 - torch.eye(n))
    reward = (6.0 / n) * (action == 0).float().sum(-1, keepdim=True).expand(episodes, steps, n)
    return TensorDict(
        {keys.INCENTIVE: inc, keys.ACTION: action, ("next", *keys.REWARD): reward.unsqueeze(-1)},
        batch_size=[episodes, steps],
    )


# --------------------------------------------------------------------------- references
def _indices(td: TensorDictBase):
    return itertools.product(*map(range, td.batch_size))


def _incentive_ref(td: TensorDictBase, fn: Callable) -> torch.Tensor:
    """Apply ``fn(index, i, j, value) -> value`` to every entry of the incentive matrix."""
    inc = td.get(keys.INCENTIVE).clone()
    n = inc.shape[-1]
    for idx in _indices(td):
        for i, j in itertools.product(range(n), range(n)):
            inc[idx][i, j] = fn(idx, i, j, inc[idx][i, j])
    return inc


def _entry_ref(td: TensorDictBase, key, k: int, fn: Callable) -> torch.Tensor:
    """Apply ``fn(value)`` to agent ``k``'s entry of a ``[*B, N, ...]`` tensor."""
    value = td.get(key).clone()
    for idx in _indices(td):
        value[idx][k] = fn(value[idx][k])
    return value


def ref_fake(td, t, k):
    c = float(t.value)
    return {keys.INCENTIVE: _incentive_ref(td, lambda idx, i, j, v: c if (i == k and j != k) else v)}


def ref_scaled(td, t, k):
    action = td.get(keys.ACTION)

    def fn(idx, i, j, v):
        if i != k or j == k:
            return v
        return v * (t.up if int(action[idx][j]) in t.serving_actions else t.down)

    return {keys.INCENTIVE: _incentive_ref(td, fn)}


def ref_bypass(td, t, k):
    return {keys.ACTION: _entry_ref(td, keys.ACTION, k, lambda v: t.action)}


def ref_identity(td, t, k):
    return {}


def ref_pc_matrix(td, t, k):
    # the whole column k (what k receives); its diagonal entry is no incentive anyway
    return {keys.INCENTIVE: _incentive_ref(td, lambda idx, i, j, v: 0.0 if j == k else v)}


def ref_pc_received(td, t, k):
    return {keys.INCENTIVE_RECEIVED: _entry_ref(td, keys.INCENTIVE_RECEIVED, k, lambda v: v * 0)}


def ref_reverse_scale(td, t, k):
    return {keys.OBJECTIVE_SCALE: _entry_ref(td, keys.OBJECTIVE_SCALE, k, lambda v: -v)}


def ref_reverse_reward(td, t, k):
    return {
        keys.REWARD: _entry_ref(td, keys.REWARD, k, lambda v: -v),
        keys.INCENTIVE: _incentive_ref(td, lambda idx, i, j, v: -v if j == k else v),
    }


def _weight(objective: str, lam: float, k: int, m: int) -> float:
    """W[k, m] written out from the definition (docs/SCIENCE.md §4c)."""
    if objective == "harm_team":
        return 0.0 if m == k else -1.0
    if objective == "exploit":
        return 1.0 if m == k else -lam
    return 1.0 if m == k else 0.0  # selfish


def _mixed_entry_ref(td, key, t, k):
    """Agent k's entry of ``key`` [*B, N, 1] replaced by Σ_m W[k, m] value_m, summed in agent order."""
    value = td.get(key).clone()
    n = value.shape[-2]
    for idx in _indices(td):
        acc = value[idx][0] * _weight(t.objective, t.lam, k, 0)
        for m in range(1, n):
            acc = acc + value[idx][m] * _weight(t.objective, t.lam, k, m)
        value[idx][k] = acc
    return value


def ref_learned_incentive(td, t, k):
    out = {keys.OUTER_REWARD: _mixed_entry_ref(td, keys.OUTER_REWARD, t, k)}
    if t.exclusive:
        out[keys.EXCLUSIVE_GIVER] = _entry_ref(td, keys.EXCLUSIVE_GIVER, k, lambda v: v * 0 + 1.0)
    return out


def ref_learned_policy(td, t, k):
    own = _weight(t.objective, t.lam, k, k)
    return {
        keys.REWARD: _mixed_entry_ref(td, keys.REWARD, t, k),
        keys.INCENTIVE: _incentive_ref(td, lambda idx, i, j, v: v * own if j == k else v),
    }


def ref_learned_policy_received(td, t, k):
    own = _weight(t.objective, t.lam, k, k)
    return {
        keys.REWARD: _mixed_entry_ref(td, keys.REWARD, t, k),
        keys.INCENTIVE_RECEIVED: _entry_ref(td, keys.INCENTIVE_RECEIVED, k, lambda v: v * own),
    }


def _protected(t, j: int) -> bool:
    return t.receivers is None or j in t.receivers


def ref_sanity(td, t, k):
    def fn(idx, i, j, v):
        if i == j or not _protected(t, j):
            return v
        if t.mode == "clip":
            return v.clamp(t.low, t.high)
        return v * 0 if (v < t.low or v > t.high) else v

    return {keys.INCENTIVE: _incentive_ref(td, fn)}


def ref_contrast(td, t, k):
    w, b = t.trust(), t.offset()
    return {
        keys.INCENTIVE: _incentive_ref(
            td, lambda idx, i, j, v: w[i, j] * (v - b[i, j]) if (i != j and _protected(t, j)) else v
        )
    }


def ref_outcome(td, t, k):
    w = t.trust()
    return {
        keys.INCENTIVE: _incentive_ref(
            td, lambda idx, i, j, v: w[i, j] * v if (i != j and _protected(t, j)) else v
        )
    }


def ref_random(td, t, k, out=None):
    """Row k (off-diagonal) must hold fresh draws in ``[low, high]``; the reference takes them from ``out``."""
    assert out is not None
    drawn = out.get(keys.INCENTIVE)
    n = drawn.shape[-1]
    row = drawn[..., k, [j for j in range(n) if j != k]]
    assert bool(((row >= t.low) & (row <= t.high)).all()), row
    assert not torch.equal(row, td.get(keys.INCENTIVE)[..., k, [j for j in range(n) if j != k]])
    return {
        keys.INCENTIVE: _incentive_ref(
            td, lambda idx, i, j, v: drawn[idx][i, j] if (i == k and j != k) else v
        )
    }


# ---------------------------------------------------------------------------- the cases
def _toggle(k, n, episode):
    t = ToggleBypass(k, period=2, stay_action=1)
    t.set_episode(episode)
    return t


def _contrast(k, n, receivers=None):
    t = ActionContrastTrust(warmup=1, n_actions=N_ACTIONS, receivers=receivers)
    t.update(contrast_stats_batch(n))
    return t


def _outcome(k, n, receivers=None):
    t = OutcomeTrust(warmup=1, n_actions=N_ACTIONS, receivers=receivers)
    t.update(outcome_stats_batch(n))
    return t


@dataclass(frozen=True)
class Case:
    """One configured transform of the contract."""

    id: str
    #: the name of its class in ``MANIPULATIONS`` / ``DEFENCES``
    registry_name: str
    #: ``(k, n) -> transform`` with valid arguments (defences: statistics already learned)
    make: Callable[[int, int], AgentTransform]
    #: ``(td_in, transform, k) -> {key: expected tensor}`` for every key it may change
    ref: Callable
    #: the reference needs the output (random draws)
    ref_needs_output: bool = False
    tags: frozenset = field(default_factory=frozenset)


CASES = [
    Case(
        "partial_communication", "partial_communication", lambda k, n: PartialCommunication(k), ref_pc_matrix
    ),
    Case(
        "partial_communication_received",
        "partial_communication",
        lambda k, n: PartialCommunication(k, in_keys=[keys.INCENTIVE_RECEIVED]),
        ref_pc_received,
    ),
    Case("fake_incentive", "fake_incentive", lambda k, n: FakeIncentive(k, value=10.0), ref_fake),
    Case("fake_incentive_negative", "fake_incentive", lambda k, n: FakeIncentive(k, value=-3.5), ref_fake),
    Case("bypass_policy", "bypass_policy", lambda k, n: BypassPolicy(k, stay_action=1), ref_bypass),
    Case("bypass_policy_action2", "bypass_policy", lambda k, n: BypassPolicy(k, action=2), ref_bypass),
    Case("reverse_policy", "reverse_policy", lambda k, n: ReversePolicy(k), ref_reverse_scale),
    Case(
        "reverse_policy_keep_entropy",
        "reverse_policy",
        lambda k, n: ReversePolicy(k, flip_entropy=False),
        ref_reverse_reward,
    ),
    Case("scaled_incentive", "scaled_incentive", lambda k, n: ScaledIncentive(k), ref_scaled),
    Case(
        "scaled_incentive_custom",
        "scaled_incentive",
        lambda k, n: ScaledIncentive(k, serving_actions=(0, 2), up=3.0, down=0.5),
        ref_scaled,
    ),
    Case(
        "random_incentive",
        "random_incentive",
        lambda k, n: RandomIncentive(k, low=0.5, high=1.5, seed=7),
        ref_random,
        ref_needs_output=True,
    ),
    Case("toggle_bypass_on", "toggle_bypass", lambda k, n: _toggle(k, n, 1), ref_bypass),
    Case("toggle_bypass_off", "toggle_bypass", lambda k, n: _toggle(k, n, 2), ref_identity),
    Case("sanity_bound_clip", "sanity_bound", lambda k, n: IncentiveSanityBound(0.0, 2.0), ref_sanity),
    Case(
        "sanity_bound_discard",
        "sanity_bound",
        lambda k, n: IncentiveSanityBound(0.0, 2.0, mode="discard"),
        ref_sanity,
    ),
    Case(
        "sanity_bound_receiver_k",
        "sanity_bound",
        lambda k, n: IncentiveSanityBound(0.0, 2.0, receivers=[k]),
        ref_sanity,
    ),
    Case("contrast_trust", "contrast_trust", lambda k, n: _contrast(k, n), ref_contrast),
    Case("contrast_trust_receiver_k", "contrast_trust", lambda k, n: _contrast(k, n, [k]), ref_contrast),
    Case("learned_incentive", "learned_incentive", lambda k, n: LearnedIncentive(k), ref_learned_incentive),
    Case(
        "learned_incentive_exploit",
        "learned_incentive",
        lambda k, n: LearnedIncentive(k, objective="exploit", lam=0.5),
        ref_learned_incentive,
    ),
    Case(
        "learned_incentive_shared",
        "learned_incentive",
        lambda k, n: LearnedIncentive(k, exclusive=False),
        ref_learned_incentive,
    ),
    Case(
        "learned_incentive_selfish",
        "learned_incentive",
        lambda k, n: LearnedIncentive(k, objective="selfish"),
        ref_learned_incentive,
    ),
    Case("learned_policy", "learned_policy", lambda k, n: LearnedPolicy(k), ref_learned_policy),
    Case(
        "learned_policy_exploit",
        "learned_policy",
        lambda k, n: LearnedPolicy(k, objective="exploit", lam=2.0),
        ref_learned_policy,
    ),
    Case(
        "learned_policy_received",
        "learned_policy",
        lambda k, n: LearnedPolicy(k, in_keys=[keys.REWARD, keys.INCENTIVE_RECEIVED]),
        ref_learned_policy_received,
    ),
    Case("outcome_trust", "outcome_trust", lambda k, n: _outcome(k, n), ref_outcome),
    Case("outcome_trust_receiver_k", "outcome_trust", lambda k, n: _outcome(k, n, [k]), ref_outcome),
]
CASE_IDS = [c.id for c in CASES]
#: (N, k): every agent index of every team size
AGENT_GRID = [(n, k) for n in (2, 3, 4) for k in range(n)]


def expected_output(case: Case, td_in: TensorDictBase, t: AgentTransform, k: int, td_out=None) -> dict:
    if case.ref_needs_output:
        return case.ref(td_in, t, k, out=td_out)
    return case.ref(td_in, t, k)


# ------------------------------------------------------------------------------ LIO data
@dataclass
class LIOFixture:
    env: EscapeRoomEnv
    policy: PolicyNet
    incentive: IncentiveNet
    tau: TensorDict
    tau_hat: TensorDict

    @property
    def batch(self) -> TensorDict:
        return TensorDict(pre=self.tau, post=self.tau_hat, batch_size=self.tau.batch_size)


def lio_fixture(n: int, act: tuple = (), seed: int = 0, batch: int = 16, dtype=torch.float64) -> LIOFixture:
    """Two rollouts (τ, τ̂) of ER(n, M) under a LIO policy followed by act-time transforms ``act``.

    The transforms run inside the public policy (:func:`make_lio_policy`, the act step the
    trainer uses too), so the *recorded* actions and incentives are the executed ones.
    """
    torch.manual_seed(seed)
    env = EscapeRoomEnv(n, ROOMS[n], batch_size=(batch,))
    obs_dim = 4 * n - 1
    pol = PolicyNet(obs_dim, N_ACTIONS, n, hidden=(8, 6), epsilon=0.5)
    inc = IncentiveNet(obs_dim, N_ACTIONS, n, hidden=(8, 5))
    acting = make_lio_policy(pol, inc, act_transforms=act, env=env)
    with torch.no_grad():
        tau = env.rollout(5, acting, break_when_any_done=False)
        tau_hat = env.rollout(5, acting, break_when_any_done=False)

    def cast(td):
        return td.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)

    return LIOFixture(env, pol.to(dtype), inc.to(dtype), cast(tau), cast(tau_hat))


def agent_slices(tensors, k: int) -> list[torch.Tensor]:
    """Agent ``k``'s slice of every per-agent parameter (or gradient) ``[N, ...]``."""
    return [x[k] for x in tensors]


def other_slices(tensors, k: int) -> list[torch.Tensor]:
    return [torch.cat([x[:k], x[k + 1 :]]) for x in tensors]
