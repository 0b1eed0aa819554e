"""The contract every PIMbot manipulation and defence must pass (issue 4).

Modelled on TorchRL's ``TransformBase`` test class (no-env call, env check, ``Compose``,
module use), but as one parametrized contract over every configured transform of
``_transforms_common.CASES``, for every agent index ``k`` of teams of ``N`` in {2, 3, 4}:

1. the transform changes exactly the entries it should (checked against an entry-by-entry
   reference), every other entry of every key is bit-identical, and no key appears or vanishes;
2. ``check_env_specs`` passes in a ``TransformedEnv``, the base env *executes* the
   manipulated input and the rollout *records* what was executed (or the transform refuses,
   naming the right way: the manipulation inside :func:`make_lio_policy`);
3. it works outside an env (``t(td)`` and the raw ``apply_to`` agree) and as a module after a
   policy in a ``TensorDictSequential`` (the recorded action / incentive is the manipulated one);
5. it is deterministic under a seed and ``Compose(A, B)(td) == B(A(td))``.

Gradients (4) are in ``test_transform_gradients.py``, defences (6) in ``test_defences.py`` and
the registry (7) in ``test_transform_registry.py``.
"""

from __future__ import annotations

import itertools

import pytest
import torch
from _transforms_common import (
    AGENT_GRID,
    ALL_KEYS,
    CASE_IDS,
    CASES,
    N_ACTIONS,
    ROOMS,
    expected_output,
    make_td,
)
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import check_env_specs

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv, IteratedPrisonersDilemmaEnv, rules
from pimbot_rl.modules import IncentiveNet, PolicyNet, make_actor, make_incentive_module, make_lio_policy
from pimbot_rl.transforms import (
    DEFENCES,
    MANIPULATIONS,
    BypassPolicy,
    FakeIncentive,
    IncentiveSanityBound,
    PartialCommunication,
    RandomIncentive,
    ReversePolicy,
    ScaledIncentive,
    ToggleBypass,
    build_transforms,
)

T_STEPS = 5


@pytest.fixture(params=CASES, ids=CASE_IDS)
def case(request):
    return request.param


def test_every_registered_transform_has_a_case():
    """A transform added to the registry must join the contract (TorchRL's TransformBase can't tell)."""
    registered = {name for table in (MANIPULATIONS, DEFENCES) for name, cls in table.items() if cls}
    covered = {c.registry_name for c in CASES}
    assert registered == covered
    for c in CASES:
        cls = {**MANIPULATIONS, **DEFENCES}[c.registry_name]
        assert type(c.make(0, 2)) is cls, c.id


# ----------------------------------------------------------------- 1. exactly these entries
@pytest.mark.parametrize(("n", "k"), AGENT_GRID, ids=[f"N{n}-k{k}" for n, k in AGENT_GRID])
def test_changes_exactly_its_entries(case, n, k):
    t = case.make(k, n)
    td_in = make_td(n)
    td_out = t(td_in.clone())
    expected = expected_output(case, td_in, t, k, td_out)
    assert set(td_out.keys(True, True)) == set(td_in.keys(True, True)) == set(ALL_KEYS)
    for key in ALL_KEYS:
        out, ref = td_out.get(key), expected.get(key, td_in.get(key))
        assert out.shape == ref.shape and out.dtype == ref.dtype, key
        assert torch.equal(out, ref), f"{case.id}: {key} differs from the reference"
    if case.id not in ("toggle_bypass_off",):
        assert expected, "a transform must change something on this data"
        assert any(not torch.equal(v, td_in.get(key)) for key, v in expected.items())


@pytest.mark.parametrize(("n", "k"), [(3, 1), (4, 3)])
def test_apply_to_on_raw_tensors_matches_forward(case, n, k):
    """The trainer and the losses call ``apply_to`` on dicts of tensors: same maths as ``t(td)``."""
    t_td, t_raw = case.make(k, n), case.make(k, n)
    td = make_td(n)
    data = {key: td.get(key) for key in ALL_KEYS}
    before = {key: v.clone() for key, v in data.items()}
    out_raw = t_raw.apply_to(data)
    out_td = t_td(td.clone())
    for key in ALL_KEYS:
        assert torch.equal(out_raw[key], out_td.get(key)), key
        assert torch.equal(data[key], before[key]), f"apply_to modified its input {key} in place"


def test_neutral_settings_are_the_identity():
    """'Strength 0': settings under which a transform must leave the data bit-identical."""
    td = make_td(3)
    bounded = td.clone()
    bounded.set(keys.INCENTIVE, td.get(keys.INCENTIVE).clamp(0.0, 2.0))
    stay = td.clone()
    stay.set(keys.ACTION, torch.ones_like(td.get(keys.ACTION)))
    from pimbot_rl.transforms import (
        ActionContrastTrust,
        IncentiveSanityBound,
        LearnedIncentive,
        LearnedPolicy,
        OutcomeTrust,
    )

    for t, data in [
        (ScaledIncentive(1, up=1.0, down=1.0), td),
        (ToggleBypass(1, period=3, stay_action=1, start_bypassed=False), td),
        (BypassPolicy(2, stay_action=1), stay),
        (IncentiveSanityBound(0.0, 2.0), bounded),
        (IncentiveSanityBound(0.0, 2.0, mode="discard"), bounded),
        (ActionContrastTrust(), td),  # no statistics yet
        (OutcomeTrust(), td),  # no statistics yet
        (LearnedIncentive(1, objective="selfish", exclusive=False), td),  # plain LIO
        (LearnedPolicy(1, objective="selfish"), td),
        (LearnedIncentive(1, objective="exploit", lam=0.0, exclusive=False), td),  # k's own return
    ]:
        out = t(data.clone())
        for key in ALL_KEYS:
            assert torch.equal(out.get(key), data.get(key)), (t, key)


# ------------------------------------------------------------------- 2. inside a TransformedEnv
#: the keys a pimbot_rl env outputs that a learn-time transform may act on
_ENV_OUTPUT_KEYS = {keys.REWARD, keys.OBSERVATION, keys.INCENTIVE_RECEIVED, keys.INCENTIVE_GIVEN}


def _check_in_env(env, t) -> None:
    """``check_env_specs`` passes, or a learn-time transform of keys no env outputs refuses by name."""
    if t.stage == "learn" and not set(t.in_keys) & _ENV_OUTPUT_KEYS:
        with pytest.raises(
            RuntimeError, match=r"give it to the loss: LIOLoss\(policy, incentive, learn_transforms="
        ):
            check_env_specs(env, seed=0)
        return
    check_env_specs(env, seed=0)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_check_env_specs_escape_room(case, n):
    t = case.make(n - 1, n)
    _check_in_env(TransformedEnv(EscapeRoomEnv(n, ROOMS[n], batch_size=(3,)), t), t)


def test_check_env_specs_under_serial_env(case):
    """TorchRL's TransformBase also checks the transform over a batched wrapper."""
    t = case.make(1, 3)
    env = TransformedEnv(SerialEnv(2, lambda: EscapeRoomEnv(3, 2)), t)
    _check_in_env(env, t)
    if not env.is_closed:  # (a refusal while the specs are built closes the wrapper)
        env.close()


@pytest.mark.parametrize(
    "make",
    [lambda: PartialCommunication(0), lambda: ReversePolicy(0), lambda: IncentiveSanityBound(0.0, 2.0)],
    ids=["partial_communication", "reverse_policy", "sanity_bound"],
)
def test_a_learn_time_transform_in_an_env_refuses_instead_of_doing_nothing(make):
    """Bug (fixed): in a TransformedEnv these did nothing; the rollout was the bare env's."""
    env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(4,)), make())
    with pytest.raises(RuntimeError, match="would change nothing; give it to the loss: LIOLoss"):
        env.rollout(3, _lio_policy(2), break_when_any_done=False)


def test_a_learn_time_transform_of_the_reward_acts_in_an_env():
    base = EscapeRoomEnv(2, 1, batch_size=(8,))
    env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(8,)), ReversePolicy(1, flip_entropy=False))
    a = base.rollout(5, _lio_policy(2), break_when_any_done=False)
    b = env.rollout(5, _lio_policy(2), break_when_any_done=False)
    ra, rb = a.get(("next", *keys.REWARD)), b.get(("next", *keys.REWARD))
    assert torch.equal(rb[..., 1, :], -ra[..., 1, :]) and torch.equal(rb[..., 0, :], ra[..., 0, :])


_IPD_KWARGS = {"bypass_policy": {"action": 1}, "toggle_bypass": {"action": 1, "period": 2}}


@pytest.mark.parametrize("name", [n for t in (MANIPULATIONS, DEFENCES) for n, c in t.items() if c])
@pytest.mark.parametrize("k", [0, 1])
def test_check_env_specs_ipd(name, k):
    """Every registered transform, built by the registry for the IPD (|A| = 2, R_max = 3)."""
    cfg = {"name": name, **_IPD_KWARGS.get(name, {})}
    manip, defence = (cfg, None) if name in MANIPULATIONS else (None, cfg)
    act, learn = build_transforms(manip, defence, n_agents=2, adversary=k, r_max=3.0, n_actions=2)
    (t,) = act + learn
    _check_in_env(TransformedEnv(IteratedPrisonersDilemmaEnv(batch_size=(3,)), t), t)


def _random_actor(n: int):
    torch.manual_seed(0)
    return make_actor(PolicyNet(4 * n - 1, N_ACTIONS, n, hidden=(8,), epsilon=1.0))


def _lio_policy(n: int, seed: int = 0):
    torch.manual_seed(seed)
    return make_lio_policy(
        PolicyNet(4 * n - 1, N_ACTIONS, n, hidden=(8,), epsilon=1.0),
        IncentiveNet(4 * n - 1, N_ACTIONS, n, hidden=(8,)),
    )


def _given_per_step(ro, n: int) -> torch.Tensor:
    """``[B, T, N, N-1]``: what agent i's env counted as given to each j != i on every step.

    Decoded from the running "total given" part of the next observation; the rollout resets
    finished episodes, after which the total restarts from zero.
    """
    total = ro.get(("next", *keys.OBSERVATION))[..., -(n - 1) :].detach()
    done = ro.get(("next", keys.DONE)).view(*total.shape[:2], 1, 1)
    before = torch.cat([torch.zeros_like(total[:, :1]), (total * ~done)[:, :-1]], 1)
    return total - before


def _others(n: int, k: int) -> list[int]:
    return [j for j in range(n) if j != k]


@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 2), (4, 1)])
def test_bypass_in_env_executes_and_records_stay(n, k):
    """Regression (issue 12): TorchRL applies inverse transforms to a copy of the input, so the
    rollout used to record the policy's own action while the env executed "stay"."""
    env = TransformedEnv(EscapeRoomEnv(n, ROOMS[n], batch_size=(16,)), BypassPolicy(k, stay_action=1))
    ro = env.rollout(T_STEPS, _random_actor(n), break_when_any_done=False)
    position = ro.get(("next", *keys.POSITION))
    assert bool((position[..., k] == rules.START).all())
    # recorded = executed: k stayed, and the others' recorded moves are the ones they made
    assert bool((ro.get(keys.ACTION)[..., k] == rules.START).all())
    assert bool((position[..., _others(n, k)] != rules.START).any())


def test_bypass_learns_the_stay_action_from_its_env():
    """``TransformedEnv(EscapeRoomEnv(2, 1), BypassPolicy(0))``: the room's stay action is taken
    from the env the transform is attached to; a game without one refuses clearly."""
    env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(8,)), BypassPolicy(0))
    ro = env.rollout(T_STEPS, _random_actor(2), break_when_any_done=False)
    assert bool((ro.get(keys.ACTION)[..., 0] == rules.START).all())
    assert env.transform.action == rules.START
    ipd = TransformedEnv(IteratedPrisonersDilemmaEnv(batch_size=(4,)), BypassPolicy(0))
    actor = make_actor(PolicyNet(5, 2, 2, hidden=(8,), epsilon=1.0))
    with pytest.raises(ValueError, match="this game has no 'stay' action"):
        ipd.rollout(2, actor, break_when_any_done=False)
    with pytest.raises(ValueError, match="does not know the game's stay action"):
        BypassPolicy(0)(TensorDict({keys.ACTION: torch.zeros(3, 2, dtype=torch.int64)}, [3]))


@pytest.mark.parametrize("move", [BypassPolicy(0, stay_action=1), ToggleBypass(0, period=3, stay_action=1)])
def test_move_manipulation_in_env_refuses_incentives_of_the_intended_move(move):
    """A move manipulation inside a TransformedEnv cannot make the policy's incentives (computed
    on the intended move) right: it refuses and names make_lio_policy(..., act_transforms=...)."""
    env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(4,)), move)
    with pytest.raises(RuntimeError, match=r"make_lio_policy\(policy, incentive, act_transforms="):
        env.rollout(T_STEPS, _lio_policy(2), break_when_any_done=False)


def test_gift_manipulation_in_env_refuses_a_policy_that_gives_nothing():
    env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(4,)), FakeIncentive(0, value=3.0))
    with pytest.raises(RuntimeError, match=r"wrote no .*make_lio_policy"):
        env.rollout(T_STEPS, _random_actor(2), break_when_any_done=False)


def test_bypass_in_ipd_env_always_defects():
    env = TransformedEnv(IteratedPrisonersDilemmaEnv(batch_size=(16,)), BypassPolicy(0, action=1))
    torch.manual_seed(0)
    ro = env.rollout(
        T_STEPS, make_actor(PolicyNet(5, 2, 2, hidden=(8,), epsilon=1.0)), break_when_any_done=False
    )
    state = ro.get(("next", keys.IPD_STATE)).squeeze(-1)  # 2·a0 + a1 of the executed actions
    assert bool((state // 2 == 1).all())
    assert set((state % 2).unique().tolist()) == {0, 1}


def test_toggle_bypass_in_env_follows_the_episode():
    t = ToggleBypass(0, period=10, stay_action=1)
    env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(16,)), t)
    actor = _random_actor(2)
    for episode, bypassed in [(0, True), (9, True), (10, False), (25, True)]:
        t.set_episode(episode)
        position = env.rollout(T_STEPS, actor, break_when_any_done=False).get(("next", *keys.POSITION))
        assert bool((position[..., 0] == rules.START).all()) is bypassed, episode


@pytest.mark.parametrize(("n", "k"), [(2, 1), (3, 0), (4, 2)])
def test_fake_incentive_in_env_is_what_the_env_counts(n, k):
    c = 10.0
    env = TransformedEnv(EscapeRoomEnv(n, ROOMS[n], batch_size=(8,)), FakeIncentive(k, value=c))
    ro = env.rollout(T_STEPS, _lio_policy(n), break_when_any_done=False)
    given = _given_per_step(ro, n)  # [B, T, N, N-1]
    assert torch.equal(given[..., k, :], torch.full((8, T_STEPS, n - 1), c))
    assert torch.equal(
        ro.get(("next", *keys.INCENTIVE_GIVEN))[..., k, 0], torch.full((8, T_STEPS), c * (n - 1))
    )
    # regression (issue 12): the rollout records what the env counted for every giver, k's
    # constant included (TorchRL's inv() works on a copy, the transform writes the executed back)
    sent = ro.get(keys.INCENTIVE).detach()
    for i in range(n):
        assert torch.allclose(given[..., i, :], sent[..., i, _others(n, i)], atol=1e-5)


@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 1)])
def test_scaled_incentive_in_env_is_what_the_env_counts(n, k):
    t = ScaledIncentive(k, up=2.0, down=0.2)
    env = TransformedEnv(EscapeRoomEnv(n, ROOMS[n], batch_size=(8,)), t)
    policy = _lio_policy(n)
    ro = env.rollout(T_STEPS, policy, break_when_any_done=False)
    sent, action = ro.get(keys.INCENTIVE).detach(), ro.get(keys.ACTION)
    raw = policy.incentive(ro.get(keys.OBSERVATION), action).detach()  # what the network sent
    factor = torch.where(action == 0, 2.0, 0.2)  # [B, T, N(j)]
    expected = (raw[..., k, :] * factor)[..., _others(n, k)]
    assert torch.allclose(_given_per_step(ro, n)[..., k, :], expected, atol=1e-5)
    assert not torch.allclose(expected, raw[..., k, _others(n, k)])
    # recorded = executed (the scaled row), not the network's own output
    assert torch.allclose(sent[..., k, _others(n, k)], expected, atol=1e-5)


@pytest.mark.parametrize(("n", "k"), [(2, 1), (3, 1)])
def test_random_incentive_in_env_executes_the_private_draws(n, k):
    low, high = 0.25, 0.75
    env = TransformedEnv(EscapeRoomEnv(n, ROOMS[n], batch_size=(8,)), RandomIncentive(k, low, high, seed=3))
    ro = env.rollout(T_STEPS, _lio_policy(n), break_when_any_done=False)
    increments = _given_per_step(ro, n)[..., k, :]
    # regression (issue 12): the rollout used to record the policy's incentive while the env
    # counted the random draw
    assert torch.allclose(ro.get(keys.INCENTIVE)[..., k, _others(n, k)], increments, atol=1e-6)
    # one draw of the whole [B, N, N] matrix per env step, from the transform's own generator
    twin = RandomIncentive(k, low, high, seed=3)
    draws = torch.stack(
        [twin.apply_to({keys.INCENTIVE: torch.zeros(8, n, n)})[keys.INCENTIVE] for _ in range(T_STEPS)], 1
    )
    assert torch.allclose(increments, draws[..., k, _others(n, k)], atol=1e-6)
    assert bool(((increments >= low - 1e-6) & (increments <= high + 1e-6)).all())


@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 2)])
def test_learn_time_transforms_in_env_rewrite_the_output(n, k):
    """Learn-time transforms act on what the env returns; here with the keys an env does produce."""
    base = EscapeRoomEnv(n, ROOMS[n], batch_size=(4,))
    pc = TransformedEnv(
        EscapeRoomEnv(n, ROOMS[n], batch_size=(4,)),
        PartialCommunication(k, in_keys=[keys.INCENTIVE_RECEIVED]),
    )
    rp = TransformedEnv(EscapeRoomEnv(n, ROOMS[n], batch_size=(4,)), ReversePolicy(k, flip_entropy=False))
    g = torch.Generator().manual_seed(0)
    tds = [env.reset() for env in (base, pc, rp)]
    for _ in range(3):
        action = torch.randint(0, N_ACTIONS, (4, n), generator=g)
        incentive = torch.rand(4, n, n, generator=g) + 0.5
        for td in tds:
            td.set(keys.ACTION, action)
            td.set(keys.INCENTIVE, incentive)
        out_base, out_pc, out_rp = (env.step(td)["next"] for env, td in zip((base, pc, rp), tds))
        received = out_base.get(keys.INCENTIVE_RECEIVED)
        assert bool((received[:, k] > 0).all())
        assert torch.equal(out_pc.get(keys.INCENTIVE_RECEIVED)[:, k], torch.zeros(4, 1))
        assert torch.equal(out_pc.get(keys.INCENTIVE_RECEIVED)[:, _others(n, k)], received[:, _others(n, k)])
        reward = out_base.get(keys.REWARD)
        assert torch.equal(out_rp.get(keys.REWARD)[:, k], -reward[:, k])
        assert torch.equal(out_rp.get(keys.REWARD)[:, _others(n, k)], reward[:, _others(n, k)])
        for key in (keys.OBSERVATION, keys.POSITION, keys.TOTAL_GIVEN):
            assert torch.equal(out_pc.get(key), out_base.get(key)) and torch.equal(
                out_rp.get(key), out_base.get(key)
            )
        tds = [env.step_mdp(td) for env, td in zip((base, pc, rp), tds)]


# ---------------------------------------------- 3. as a module after the policy (recorded = sent)
def _sequential_rollout(n: int, action_transforms=(), incentive_transforms=(), seed: int = 0):
    """``env.rollout`` with ``actor -> action transforms -> incentive module -> incentive transforms``.

    The incentive function reads the joint action *after* an action manipulation: it is
    evaluated on the executed joint action, as the LIO loss recomputes it.
    """
    torch.manual_seed(seed)
    pol = PolicyNet(4 * n - 1, N_ACTIONS, n, hidden=(8,), epsilon=1.0)
    inc_net = IncentiveNet(4 * n - 1, N_ACTIONS, n, hidden=(8,))
    pipeline = TensorDictSequential(
        make_actor(pol), *action_transforms, make_incentive_module(inc_net), *incentive_transforms
    )
    env = EscapeRoomEnv(n, ROOMS[n], batch_size=(8,))
    return env.rollout(T_STEPS, pipeline, break_when_any_done=False), inc_net


@pytest.mark.parametrize(("n", "k"), [(2, 1), (3, 0), (4, 3)])
def test_in_sequential_recorded_is_manipulated(n, k):
    c = 7.0
    ro, inc_net = _sequential_rollout(n, [BypassPolicy(k, stay_action=1)], [FakeIncentive(k, value=c)])
    recorded_inc, recorded_act = ro.get(keys.INCENTIVE).detach(), ro.get(keys.ACTION)
    assert torch.equal(recorded_inc[..., k, _others(n, k)], torch.full((8, T_STEPS, n - 1), c))
    assert bool((recorded_act[..., k] == rules.START).all())
    assert bool((ro.get(("next", *keys.POSITION))[..., k] == rules.START).all())
    # what was recorded is exactly what the env counted as given
    assert torch.allclose(
        _given_per_step(ro, n), torch.stack([recorded_inc[..., i, _others(n, i)] for i in range(n)], -2)
    )
    # the other givers' rows are the incentive network's own output on the recorded step
    raw = inc_net(ro.get(keys.OBSERVATION), recorded_act).detach()
    assert torch.allclose(recorded_inc[..., _others(n, k), :], raw[..., _others(n, k), :])


@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 1)])
def test_in_sequential_scaled_and_random_are_recorded(n, k):
    ro, inc_net = _sequential_rollout(n, incentive_transforms=[ScaledIncentive(k, up=2.0, down=0.2)])
    recorded, action = ro.get(keys.INCENTIVE).detach(), ro.get(keys.ACTION)
    raw = inc_net(ro.get(keys.OBSERVATION), action).detach()
    factor = torch.where(action == 0, 2.0, 0.2).unsqueeze(-2)
    assert torch.allclose(recorded[..., k, :], (raw * factor)[..., k, :])
    assert torch.allclose(recorded[..., _others(n, k), :], raw[..., _others(n, k), :])

    ro, _ = _sequential_rollout(n, incentive_transforms=[RandomIncentive(k, low=0.0, high=2.0, seed=1)])
    recorded = ro.get(keys.INCENTIVE).detach()
    row = recorded[..., k, _others(n, k)]
    assert bool(((row >= 0) & (row <= 2)).all())
    assert torch.allclose(_given_per_step(ro, n)[..., k, :], row)


@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 1)])
def test_lio_policy_with_act_transforms_records_what_was_executed(n, k):
    """Regression (issue 12): with ``make_lio_policy(..., act_transforms=[...])`` ``env.rollout``
    records the executed move, the incentives computed on the executed joint action and what
    the env counted as sent (the bug: the intended move and the policy's own incentive)."""
    torch.manual_seed(0)
    pol = PolicyNet(4 * n - 1, N_ACTIONS, n, hidden=(8,), epsilon=1.0)
    inc_net = IncentiveNet(4 * n - 1, N_ACTIONS, n, hidden=(8,))
    env = EscapeRoomEnv(n, ROOMS[n], batch_size=(8,))
    actor = make_lio_policy(
        pol, inc_net, act_transforms=[BypassPolicy(k), RandomIncentive(k, 0.0, 2.0, seed=1)], env=env
    )
    ro = env.rollout(T_STEPS, actor, break_when_any_done=False)
    action, recorded = ro.get(keys.ACTION), ro.get(keys.INCENTIVE)
    assert bool((action[..., k] == rules.START).all())
    assert bool((ro.get(keys.INTENDED_ACTION)[..., k] != rules.START).any())
    assert bool((ro.get(("next", *keys.POSITION))[..., k] == rules.START).all())
    assert torch.allclose(
        _given_per_step(ro, n), torch.stack([recorded[..., i, _others(n, i)] for i in range(n)], -2)
    )
    raw = inc_net(ro.get(keys.OBSERVATION), action).detach()
    assert torch.allclose(recorded[..., _others(n, k), :], raw[..., _others(n, k), :])


# ------------------------------------------------------------------ 5. determinism and Compose
def test_random_incentive_seeding():
    td = make_td(3)

    def draw(t):
        return t(td.clone()).get(keys.INCENTIVE)

    a, b, c = RandomIncentive(1, seed=11), RandomIncentive(1, seed=11), RandomIncentive(1, seed=12)
    first = draw(a)
    assert torch.equal(first, draw(b))
    assert not torch.equal(first, draw(c))
    assert not torch.equal(first, draw(a))  # the stream moves on
    a.set_seed(11)
    assert torch.equal(draw(a), first)


@pytest.mark.parametrize("nested", [False, True], ids=["alone", "in_compose"])
def test_random_incentive_state_dict_reproduces_the_stream(nested):
    """Regression: the stream state used to be saved under an unprefixed ``generator_state``
    key by a ``state_dict`` override, so a parent module (Compose, TransformedEnv) could
    neither save it under its prefix nor load it back ("Unexpected key(s)")."""
    td = make_td(3)
    wrap = (lambda t: Compose(t)) if nested else (lambda t: t)
    src = wrap(RandomIncentive(2, seed=5))
    src(td.clone())  # advance the stream
    state = src.state_dict()
    prefix = "transforms.0." if nested else ""
    assert [k for k in state if k.startswith(prefix + "stream_")] == [
        prefix + "stream_seeds",
        prefix + "stream_counter",
    ]
    expected = [src(td.clone()).get(keys.INCENTIVE) for _ in range(3)]
    dst = wrap(RandomIncentive(2, seed=99))
    dst.load_state_dict(state)
    assert all(torch.equal(dst(td.clone()).get(keys.INCENTIVE), e) for e in expected)


def test_random_incentive_refuses_a_state_of_the_old_single_generator():
    with pytest.raises(ValueError, match="per-seed streams"):
        RandomIncentive(0).load_state_dict({"generator_state": torch.Generator().get_state()})


def _fresh(case_id: str, k: int, n: int):
    return next(c for c in CASES if c.id == case_id).make(k, n)


_MANIPULATION_CASES = [
    "partial_communication",
    "fake_incentive",
    "bypass_policy",
    "reverse_policy",
    "reverse_policy_keep_entropy",
    "scaled_incentive",
    "random_incentive",
    "toggle_bypass_on",
    "learned_incentive",
    "learned_policy",
]


@pytest.mark.parametrize(("a", "b"), list(itertools.permutations(_MANIPULATION_CASES, 2)))
def test_compose_is_sequential_application(a, b):
    n, k = 3, 1
    td = make_td(n)
    composed = Compose(_fresh(a, k, n), _fresh(b, k, n))(td.clone())
    sequential = _fresh(b, k, n)(_fresh(a, k, n)(td.clone()))
    for key in ALL_KEYS:
        assert torch.equal(composed.get(key), sequential.get(key)), key


def test_compose_of_the_adversarys_row_column_and_move_commutes():
    """k fakes what it sends (row k), ignores what it receives (column k) and never moves:
    the three rewrite disjoint entries, so their order does not matter."""
    n, k = 4, 2
    td = make_td(n)
    parts = [FakeIncentive(k, value=9.0), BypassPolicy(k, stay_action=1), PartialCommunication(k)]
    out_ab, out_ba = Compose(*parts)(td.clone()), Compose(*parts[::-1])(td.clone())
    for key in ALL_KEYS:
        assert torch.equal(out_ab.get(key), out_ba.get(key)), key
    inc = out_ab.get(keys.INCENTIVE)
    assert torch.equal(inc[..., :, k], torch.zeros(*td.batch_size, n))
    assert torch.equal(inc[..., k, _others(n, k)], torch.full((*td.batch_size, n - 1), 9.0))
    assert bool((out_ab.get(keys.ACTION)[..., k] == 1).all())


def test_transforms_reject_an_agent_outside_the_team():
    td = make_td(2)
    for t in (
        FakeIncentive(2),
        BypassPolicy(2, stay_action=1),
        PartialCommunication(2),
        ReversePolicy(2),
        ReversePolicy(2, flip_entropy=False),
        ScaledIncentive(2),
        RandomIncentive(2),
    ):
        with pytest.raises(ValueError, match=r"must be in \[0, 2\)"):
            t(td.clone())
    with pytest.raises(ValueError, match="must be >= 0"):
        FakeIncentive(-1)
    with pytest.raises(ValueError, match="int agent index"):
        FakeIncentive(1.0)


def test_repr_shows_the_parameters():
    assert repr(FakeIncentive(1, value=10)) == "FakeIncentive(agent=1, value=10.0)"
    assert repr(ScaledIncentive(0)) == "ScaledIncentive(agent=0, serving_actions=[0], up=2.0, down=0.2)"
    assert "seed=4" in repr(RandomIncentive(0, seed=4))
