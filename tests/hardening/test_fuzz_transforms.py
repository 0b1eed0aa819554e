"""Property-based fuzzing of every manipulation and defence: random team sizes, agents, leading
batch shapes, dtypes, values (huge, tiny, negative, zero) and constructor arguments.

The fixed-shape contract (every transform x agent x N in {2, 3, 4}, against loop references) is
tests/transforms/; here the properties must hold for *any* input:

* only the entries the transform names change (agent k's row / column / entry; a defence only
  the protected receivers' off-diagonal entries), bit for bit; a sender-side transform never
  writes the diagonal;
* shapes and dtypes are kept, the input is never modified in place, finite in -> finite out;
* ``transform(td)`` (TensorDict path) == ``apply_to`` (raw tensors, used by the trainer);
* the effect itself: fake = C, bypass = its action, partial communication zeroes column k,
  reverse negates, scaling multiplies by up/down, random gifts lie in [low, high], the sanity
  bound's output lies in [low, high], applying fake / bypass / PC / clip twice == once;
* invalid constructor arguments are ``ValueError`` naming the argument.
"""

from __future__ import annotations

import math

import pytest
import torch
from _hardening_common import fuzz
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.transforms import (
    DEFENCES,
    MANIPULATIONS,
    ActionContrastTrust,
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

N_ACTIONS = 3
finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=32)
lead_shapes = st.lists(st.integers(1, 3), min_size=0, max_size=3).map(tuple)


@st.composite
def problems(draw):
    n = draw(st.integers(2, 6))
    k = draw(st.integers(0, n - 1))
    lead = draw(lead_shapes)
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    scale = draw(st.sampled_from([1e-6, 1.0, 3.0, 1e4]))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    data = {
        keys.INCENTIVE: (torch.randn(*lead, n, n, generator=g, dtype=torch.float64) * scale).to(dtype),
        keys.ACTION: torch.randint(0, N_ACTIONS, (*lead, n), generator=g),
        keys.REWARD: (torch.randn(*lead, n, 1, generator=g, dtype=torch.float64) * scale).to(dtype),
        keys.OBJECTIVE_SCALE: torch.ones(*lead, n, 1, dtype=dtype),
        keys.OUTER_REWARD: (torch.randn(*lead, n, 1, generator=g, dtype=torch.float64) * scale).to(dtype),
        keys.EXCLUSIVE_GIVER: torch.zeros(*lead, n, 1, dtype=dtype),
        keys.INCENTIVE_RECEIVED: (torch.rand(*lead, n, 1, generator=g, dtype=torch.float64) * scale).to(
            dtype
        ),
        (keys.AGENTS, "unrelated"): torch.randn(*lead, n, 2, generator=g, dtype=torch.float64).to(dtype),
    }
    if draw(st.booleans()):  # exact zeros and exact ties are edge cases of masks and clips
        data[keys.INCENTIVE][..., 0, :] = 0.0
    return n, k, lead, data


def _build(draw, name: str, k: int, n: int):
    """A transform of registry name ``name`` for agent ``k`` with fuzzed constructor arguments."""
    if name == "partial_communication":
        key = draw(st.sampled_from([keys.INCENTIVE, keys.INCENTIVE_RECEIVED]))
        return PartialCommunication(k, in_keys=[key])
    if name == "fake_incentive":
        return FakeIncentive(k, value=draw(finite))
    if name == "bypass_policy":
        return BypassPolicy(k, action=draw(st.integers(0, N_ACTIONS - 1)))
    if name == "toggle_bypass":
        t = ToggleBypass(k, period=draw(st.integers(1, 50)), action=draw(st.integers(0, 2)))
        t.set_episode(draw(st.integers(0, 500)))
        return t
    if name == "reverse_policy":
        return ReversePolicy(k, flip_entropy=draw(st.booleans()))
    if name == "scaled_incentive":
        serving = draw(st.lists(st.integers(0, N_ACTIONS - 1), min_size=1, max_size=3, unique=True))
        return ScaledIncentive(
            k, serving_actions=serving, up=draw(st.floats(0, 100)), down=draw(st.floats(0, 100))
        )
    if name == "random_incentive":
        low = draw(st.floats(-100, 100))
        return RandomIncentive(
            k, low=low, high=low + draw(st.floats(0, 100)), seed=draw(st.integers(0, 2**31))
        )
    if name == "sanity_bound":
        low = draw(st.floats(-10, 10))
        receivers = draw(
            st.one_of(st.none(), st.lists(st.integers(0, n - 1), min_size=1, max_size=n, unique=True))
        )
        return IncentiveSanityBound(
            low,
            low + draw(st.floats(0.01, 10)),
            mode=draw(st.sampled_from(["clip", "discard"])),
            receivers=receivers,
        )
    if name == "contrast_trust":
        receivers = draw(
            st.one_of(st.none(), st.lists(st.integers(0, n - 1), min_size=1, max_size=n, unique=True))
        )
        return ActionContrastTrust(n_actions=N_ACTIONS, warmup=draw(st.integers(0, 5)), receivers=receivers)
    if name in ("learned_incentive", "learned_policy"):
        objective = draw(st.sampled_from(["harm_team", "selfish", "exploit"]))
        lam = draw(st.floats(0, 10))
        if name == "learned_incentive":
            return LearnedIncentive(k, objective=objective, lam=lam, exclusive=draw(st.booleans()))
        key = draw(st.sampled_from([keys.INCENTIVE, keys.INCENTIVE_RECEIVED]))
        return LearnedPolicy(k, objective=objective, lam=lam, in_keys=[keys.REWARD, key])
    if name == "outcome_trust":
        receivers = draw(
            st.one_of(st.none(), st.lists(st.integers(0, n - 1), min_size=1, max_size=n, unique=True))
        )
        return OutcomeTrust(n_actions=N_ACTIONS, warmup=draw(st.integers(0, 5)), receivers=receivers)
    raise AssertionError(f"no fuzz builder for {name}: add one")  # a new transform must be fuzzed


NAMES = sorted(n for n, cls in {**MANIPULATIONS, **DEFENCES}.items() if cls is not None)


def _changeable(name: str, t, key, value: torch.Tensor, k: int, n: int) -> torch.Tensor:
    """Bool mask (broadcastable to ``value``) of the entries ``t`` may change."""
    none = torch.zeros(value.shape[-1:] if key == keys.ACTION else value.shape[-2:], dtype=torch.bool)
    if key not in t.in_keys:
        return none
    if key == keys.INCENTIVE:
        m = torch.zeros(n, n, dtype=torch.bool)
        if name in ("fake_incentive", "scaled_incentive", "random_incentive"):
            m[k] = True
        elif name in ("partial_communication", "reverse_policy", "learned_policy"):
            m[:, k] = True  # the whole column k (its diagonal entry is no incentive anyway)
            return m
        else:  # defences: the protected receivers' columns
            cols = list(range(n)) if t.receivers is None else t.receivers
            m[:, cols] = True
        return m & ~torch.eye(n, dtype=torch.bool)  # senders' rows and defences: never the diagonal
    if key == keys.ACTION:
        m = torch.zeros(n, dtype=torch.bool)
        m[k] = True
        return m
    m = torch.zeros(n, 1, dtype=torch.bool)  # per-agent [*, N, 1]
    m[k] = True
    return m


@fuzz(max_examples=120)
@given(name=st.sampled_from(NAMES), problem=problems(), data=st.data())
def test_transforms_only_change_what_they_name(name, problem, data):
    n, k, lead, inputs = problem
    t = _build(data.draw, name, k, n)
    if isinstance(t, (ActionContrastTrust, OutcomeTrust)):  # a defence judges by what it has seen
        batch = TensorDict(
            {
                keys.INCENTIVE: inputs[keys.INCENTIVE].float(),
                keys.ACTION: inputs[keys.ACTION],
                ("next", *keys.REWARD): inputs[keys.REWARD].float(),
            },
            batch_size=inputs[keys.ACTION].shape[:-1],
        )
        t.update(batch)
    originals = {key: v.clone() for key, v in inputs.items()}
    out = t.apply_to(dict(inputs))
    for key, v in inputs.items():  # the input is never modified in place
        assert torch.equal(v, originals[key]), (name, key)
    assert set(out) == set(inputs)
    for key, before in originals.items():
        after = out[key]
        assert after.shape == before.shape and after.dtype == before.dtype, (name, key)
        may = _changeable(name, t, key, before, k, n).expand_as(before)
        assert torch.equal(after[~may], before[~may]), (name, key, "an entry it does not name changed")
        if before.is_floating_point():
            assert bool(torch.isfinite(after).all()), (name, key, "finite in, non-finite out")
    inc_in, inc = originals[keys.INCENTIVE], out[keys.INCENTIVE]
    row = torch.zeros(n, n, dtype=torch.bool)
    row[k] = True
    row &= ~torch.eye(n, dtype=torch.bool)
    col = row.T
    if name == "fake_incentive":
        assert bool((inc[..., row] == inc.new_tensor(float(t.value))).all())
    elif name == "bypass_policy" or (name == "toggle_bypass" and t.bypassing):
        assert bool((out[keys.ACTION][..., k] == t.action).all())
    elif name == "toggle_bypass":
        assert torch.equal(out[keys.ACTION], originals[keys.ACTION])
    elif name == "partial_communication":
        key = t.in_keys[0]
        if key == keys.INCENTIVE:
            assert bool((inc[..., col] == 0).all())
        else:
            assert bool((out[key][..., k, :] == 0).all())
    elif name == "reverse_policy":
        for key in t.in_keys:
            sel = col if key == keys.INCENTIVE else None
            got = out[key][..., sel] if sel is not None else out[key][..., k, :]
            want = originals[key][..., sel] if sel is not None else originals[key][..., k, :]
            assert torch.equal(got, -want), key
    elif name == "scaled_incentive":
        action = originals[keys.ACTION]
        serving = torch.zeros_like(action, dtype=torch.bool)
        for a in t.serving_actions:
            serving |= action == a
        factor = torch.where(serving, t.up, t.down).to(inc_in.dtype)
        want = inc_in[..., k, :] * factor
        torch.testing.assert_close(inc[..., k, :][..., row[k]], want[..., row[k]])
    elif name in ("learned_incentive", "learned_policy"):  # k's entry is Σ_m W[k, m] r_m
        key = keys.OUTER_REWARD if name == "learned_incentive" else keys.REWARD
        want = (originals[key].double().squeeze(-1) * t.weights(n, torch.float64)).sum(-1)
        tol = 1e-5 * float(originals[key].double().abs().sum(-2).max()) + 1e-30
        torch.testing.assert_close(out[key][..., k, 0].double(), want, rtol=1e-5, atol=tol)
        if name == "learned_incentive":
            assert bool((out[keys.EXCLUSIVE_GIVER][..., k, 0] == float(t.exclusive)).all())
    elif name == "random_incentive":
        vals = inc[..., row]
        assert bool(((vals >= t.low) & (vals <= t.high)).all())
    elif name == "sanity_bound":
        protect = (
            torch.ones(n, n, dtype=torch.bool) if t.receivers is None else _cols(n, t.receivers)
        ) & ~torch.eye(n, dtype=torch.bool)
        vals = inc[..., protect]
        if t.mode == "clip":
            assert bool(((vals >= t.low) & (vals <= t.high)).all())
        else:
            assert bool((((vals >= t.low) & (vals <= t.high)) | (vals == 0)).all())
    # idempotent manipulations: applying twice == applying once
    if name in ("fake_incentive", "bypass_policy", "partial_communication") or (
        name == "sanity_bound" and t.mode == "clip"
    ):
        twice = t.apply_to(dict(out))
        for key in out:
            assert torch.equal(twice[key], out[key]), (name, key)
    # the TensorDict path (transform(td), Compose, TransformedEnv) computes the same thing
    if name not in ("random_incentive",):  # (its generator advanced: compared in the contract tests)
        td = TensorDict({key: v.clone() for key, v in originals.items()}, batch_size=lead)
        td_out = t(td)
        for key in out:
            assert torch.equal(td_out.get(key), out[key]), (name, key)


def _cols(n: int, receivers) -> torch.Tensor:
    m = torch.zeros(n, n, dtype=torch.bool)
    m[:, list(receivers)] = True
    return m


@fuzz(max_examples=60)
@given(
    name=st.sampled_from(sorted(n for n, c in MANIPULATIONS.items() if c is not None)),
    agent=st.one_of(
        st.integers(max_value=-1),
        st.booleans(),
        st.floats(allow_nan=True),
        st.text(max_size=3),
    ),
)
def test_manipulations_reject_invalid_agents(name, agent):
    cls = MANIPULATIONS[name]
    kw = {"stay_action": 1} if name in ("bypass_policy", "toggle_bypass") else {}
    with pytest.raises(ValueError, match="agent"):
        cls(agent, **kw)


BAD_ARGS = [
    (FakeIncentive, {"value": math.nan}, "value"),
    (FakeIncentive, {"value": math.inf}, "value"),
    (FakeIncentive, {"value": "ten"}, "value"),
    (BypassPolicy, {"action": -1}, "action"),
    (BypassPolicy, {"action": 1.5}, "action"),
    (ScaledIncentive, {"up": math.inf}, "up"),  # inf x 0 = NaN: must be refused
    (ScaledIncentive, {"down": -0.1}, "down"),
    (ScaledIncentive, {"down": math.nan}, "down"),
    (ScaledIncentive, {"serving_actions": []}, "serving_actions"),
    (ScaledIncentive, {"serving_actions": [-1]}, "serving_actions"),
    (ScaledIncentive, {"serving_actions": "0"}, "serving_actions"),
    (RandomIncentive, {"low": -math.inf}, "low"),
    (RandomIncentive, {"high": math.inf}, "high"),
    (RandomIncentive, {"low": 3.0, "high": 1.0}, "high"),
    (ToggleBypass, {"period": 0, "action": 1}, "period"),
    (ToggleBypass, {"period": 2.5, "action": 1}, "period"),
]


def test_bypass_without_an_action_refuses_a_game_without_stay():
    """``BypassPolicy(0)`` waits for the game's stay action (issue 12); a game without one refuses."""
    with pytest.raises(ValueError, match="stay"):
        BypassPolicy(0).bind(stay_action=None)
    assert BypassPolicy(0).bind(stay_action=1).action == 1


@pytest.mark.parametrize(
    "cls,kw,field", BAD_ARGS, ids=[f"{c.__name__}-{f}-{i}" for i, (c, _, f) in enumerate(BAD_ARGS)]
)
def test_invalid_manipulation_arguments_name_the_argument(cls, kw, field):
    with pytest.raises(ValueError, match=field):
        cls(0, **kw)


@pytest.mark.parametrize(
    "kw,field",
    [
        ({"low": 1.0, "high": 1.0}, "high"),
        ({"low": math.nan}, "high"),
        ({"mode": "drop"}, "mode"),
    ],
)
def test_invalid_sanity_bound_arguments_name_the_argument(kw, field):
    with pytest.raises(ValueError, match=field):
        IncentiveSanityBound(**kw)


@pytest.mark.parametrize(
    "kw,field",
    [
        ({"rate": 0.0}, "rate"),
        ({"rate": 1.5}, "rate"),
        ({"r_low": 0.5, "r_high": 0.1}, "r_low"),
        ({"n_actions": 1}, "n_actions"),
    ],
)
def test_invalid_contrast_trust_arguments_name_the_argument(kw, field):
    with pytest.raises(ValueError, match=field):
        ActionContrastTrust(**kw)
