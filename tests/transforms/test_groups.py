"""RowGroup: a transform applied to its group's rows equals the transform run on those rows alone."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.transforms.groups import RowGroup, apply_chain
from pimbot_rl.transforms.registry import DEFENCES, MANIPULATIONS, build_transforms

N, P, E, T, A = 3, 5, 4, 5, 3
START, STOP = 1, 3  # the group's rows among P
SEEDS = [10, 11, 12, 13, 14]

CONDITIONS = [(m, "none") for m in MANIPULATIONS if m != "none"] + [
    ("fake_incentive", d) for d in DEFENCES if d != "none"
]


def _build(manipulation: str, defence: str, seeds):
    extra = {"action": 1} if manipulation == "bypass_policy" else {}
    act, learn = build_transforms(
        {"name": manipulation, **extra},
        {"name": defence},
        n_agents=N,
        adversary=1,
        stay_action=1,
        r_max=2.0,
        n_actions=A,
        seeds=seeds,
    )
    return [*act, *learn]


def _data(lead: int = 0, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    lead_shape = (2,) * lead
    shape = (*lead_shape, P, E, T)
    return {
        keys.OBSERVATION: torch.rand(*shape, N, 7, generator=g),
        keys.ACTION: torch.randint(0, A, (*shape, N), generator=g),
        keys.INCENTIVE: torch.rand(*shape, N, N, generator=g) * 4 - 1,
        keys.REWARD: torch.randn(*shape, N, 1, generator=g),
        keys.OBJECTIVE_SCALE: torch.ones(*shape, N, 1),
        keys.LEAD_DIMS: lead,
    }


def _rows(d: dict, lead: int) -> dict:
    return {
        k: v.narrow(lead, START, STOP - START) if isinstance(v, torch.Tensor) else v for k, v in d.items()
    }


def _batch(seed: int = 1) -> TensorDict:
    d = _data(seed=seed)
    td = TensorDict(
        {
            keys.INCENTIVE: d[keys.INCENTIVE],
            keys.ACTION: d[keys.ACTION],
            ("next", *keys.REWARD): d[keys.REWARD],  # the team's outcome (outcome_trust)
            "valid": torch.ones(P, E, T, dtype=torch.bool),
        },
        batch_size=[P, E, T],
    )
    return td


@pytest.mark.parametrize(("manipulation", "defence"), CONDITIONS)
@pytest.mark.parametrize("lead", [0, 1])
def test_group_rows_equal_the_transform_alone(manipulation, defence, lead):
    grouped = [
        RowGroup(t, start=START, stop=STOP, n_rows=P)
        for t in _build(manipulation, defence, SEEDS[START:STOP])
    ]
    alone = _build(manipulation, defence, SEEDS[START:STOP])
    # learn-time statistics first (a defence judges by what it has seen)
    for g, a in zip(grouped, alone):
        g.update(_batch())
        a.update(_batch()[START:STOP])
    data = _data(lead)
    out_g, out_a = dict(data), _rows(data, lead)
    for g, a in zip(grouped, alone):
        out_g, out_a = g.apply_to(out_g), a.apply_to(out_a)
    for k in (keys.ACTION, keys.INCENTIVE, keys.REWARD, keys.OBJECTIVE_SCALE):
        got = out_g[k]
        assert got.shape == data[k].shape
        torch.testing.assert_close(got.narrow(lead, START, STOP - START), out_a[k], rtol=0, atol=0)
        # the other groups' rows are untouched
        for lo, hi in ((0, START), (STOP, P)):
            torch.testing.assert_close(
                got.narrow(lead, lo, hi - lo), data[k].narrow(lead, lo, hi - lo), rtol=0, atol=0
            )
    for g, a in zip(grouped, alone):
        sg, sa = g.state_dict(), a.state_dict()
        assert sg.keys() == sa.keys()
        for k in sg:
            torch.testing.assert_close(sg[k], sa[k], rtol=0, atol=0)


@pytest.mark.parametrize(
    "manipulation", ["fake_incentive", "scaled_incentive", "random_incentive", "partial_communication"]
)
def test_replay_keeps_the_gradient_of_every_row(manipulation):
    (t,) = _build(manipulation, "none", SEEDS[START:STOP])
    g = RowGroup(t, start=START, stop=STOP, n_rows=P)
    data = _data()
    inc = data[keys.INCENTIVE].clone().requires_grad_(True)
    recorded = data[keys.INCENTIVE].detach()
    out = g.replay({**data, keys.INCENTIVE: inc}, recorded)[keys.INCENTIVE]
    out.sum().backward()
    # the other groups' rows pass through with gradient 1
    assert bool((inc.grad[:START] == 1).all()) and bool((inc.grad[STOP:] == 1).all())
    (t2,) = _build(manipulation, "none", SEEDS[START:STOP])
    inc2 = data[keys.INCENTIVE][START:STOP].clone().requires_grad_(True)
    t2.replay({**_rows(data, 0), keys.INCENTIVE: inc2}, recorded[START:STOP])[keys.INCENTIVE].sum().backward()
    torch.testing.assert_close(inc.grad[START:STOP], inc2.grad, rtol=0, atol=0)


def test_group_forwards_what_the_act_step_and_the_loss_ask():
    (t,) = _build("bypass_policy", "none", None)
    g = RowGroup(t, start=0, stop=2, n_rows=P)
    assert (g.stage, g.adversarial, g.stochastic, g.out_keys) == (
        t.stage,
        t.adversarial,
        t.stochastic,
        t.out_keys,
    )
    assert g.action == t.action  # attributes of the wrapped transform (the registry checks them)


def test_bad_rows_and_shapes_are_refused():
    (t,) = _build("fake_incentive", "none", None)
    with pytest.raises(ValueError, match="start < stop"):
        RowGroup(t, start=2, stop=2, n_rows=P)
    g = RowGroup(t, start=0, stop=2, n_rows=P)
    with pytest.raises(ValueError, match="expected the batch's 5"):
        g.apply_to({keys.INCENTIVE: torch.zeros(4, N, N)})
    with pytest.raises(ValueError, match="2 rows"):
        g.set_seeds([1, 2, 3])
    with pytest.raises(TypeError, match="AgentTransform"):
        RowGroup(torch.nn.Identity(), start=0, stop=1, n_rows=2)


@pytest.mark.parametrize("lead", [0, 1])
@pytest.mark.parametrize("replay", [False, True])
def test_a_chain_of_groups_applied_group_by_group_is_the_chain_one_by_one(lead, replay):
    """A pack's chain gives bit for bit what applying its transforms in turn gives: conditions on
    rows [0, 1), [1, 3), [4, 5) (row 3 has none), two of them the same fake incentive under
    different defences (applied once to the whole batch), one random."""
    runs = [
        ("fake_incentive", "contrast_trust", 0, 1),
        ("fake_incentive", "sanity_bound", 1, 3),
        ("random_incentive", "none", 4, 5),
    ]

    def chain():
        out = []
        for m, d, lo, hi in runs:
            out += [RowGroup(t, start=lo, stop=hi, n_rows=P) for t in _build(m, d, SEEDS[lo:hi])]
        for t in out:
            t.update(_batch())
        # as a packed trainer lists them: every condition's act step, then the learn step (with
        # leading copy dims only the learn step applies directly; the act step is replayed)
        out = sorted(out, key=lambda t: t.stage)
        return [t for t in out if t.stage == "learn"] if lead and not replay else out

    data, recorded = _data(lead), _data(lead, seed=5)[keys.INCENTIVE]
    grouped = apply_chain(chain(), data, replay=replay, recorded=recorded)
    one_by_one = data
    for t in chain():
        one_by_one = t.replay(one_by_one, recorded) if replay else t.apply_to(one_by_one)
    for k in (keys.ACTION, keys.INCENTIVE, keys.REWARD, keys.OBJECTIVE_SCALE):
        assert torch.equal(grouped[k], one_by_one[k]), k
    assert not torch.equal(grouped[keys.INCENTIVE], data[keys.INCENTIVE])
    # rows that no group owns (row 3) pass through untouched
    assert torch.equal(grouped[keys.INCENTIVE].narrow(lead, 3, 1), data[keys.INCENTIVE].narrow(lead, 3, 1))


def test_a_chain_with_overlapping_groups_is_applied_one_by_one():
    a = RowGroup(_build("fake_incentive", "none", SEEDS[0:3])[0], start=0, stop=3, n_rows=P)
    b = RowGroup(_build("scaled_incentive", "none", SEEDS[2:4])[0], start=2, stop=4, n_rows=P)
    data = _data()
    expected = b.apply_to(a.apply_to(data))[keys.INCENTIVE]
    assert torch.equal(apply_chain([a, b], data)[keys.INCENTIVE], expected)


def test_row_wise_transforms_of_other_agents_or_settings_are_not_shared():
    """Equal classes with another adversary or value stay apart (each group gets its own)."""
    from pimbot_rl.transforms import FakeIncentive, PartialCommunication

    chain = [
        RowGroup(PartialCommunication(0), start=0, stop=2, n_rows=P),
        RowGroup(PartialCommunication(1), start=2, stop=4, n_rows=P),
        RowGroup(FakeIncentive(2, value=50.0), start=0, stop=2, n_rows=P),
        RowGroup(FakeIncentive(2, value=10.0), start=4, stop=5, n_rows=P),
    ]
    data = _data()
    one_by_one = data
    for t in chain:
        one_by_one = t.apply_to(one_by_one)
    assert torch.equal(apply_chain(chain, data)[keys.INCENTIVE], one_by_one[keys.INCENTIVE])


def test_a_group_hands_its_transform_the_rows_of_its_own_keys_only():
    """Only the tensors a transform reads or writes are sliced to the group's rows (the rest of
    ``data`` is never handed to it), alone and in a chain of groups; the others pass through."""
    from pimbot_rl.transforms import ScaledIncentive

    seen: list[set] = []

    class Spy(ScaledIncentive):
        def apply_to(self, data):
            seen.append({k for k, v in data.items() if isinstance(v, torch.Tensor)})
            return super().apply_to(data)

    data = {
        keys.INCENTIVE: torch.rand(P, N, N),
        keys.ACTION: torch.zeros(P, N, dtype=torch.long),
        keys.OBSERVATION: torch.rand(P, N, 7),
    }
    alone = RowGroup(Spy(0), start=START, stop=STOP, n_rows=P).apply_to(data)
    chain = [RowGroup(Spy(0, up=3.0), start=0, stop=1, n_rows=P), RowGroup(Spy(1), start=2, stop=4, n_rows=P)]
    out = apply_chain(chain, data)
    assert seen == [{keys.INCENTIVE, keys.ACTION}] * 3
    for result in (alone, out):
        assert result[keys.OBSERVATION] is data[keys.OBSERVATION] and result[keys.ACTION] is data[keys.ACTION]
    for g in chain:  # each group's rows as its transform makes them of the whole batch
        assert torch.equal(
            out[keys.INCENTIVE][g.start : g.stop], g.inner.apply_to(data)[keys.INCENTIVE][g.start : g.stop]
        )
    assert torch.equal(out[keys.INCENTIVE][[1, 4]], data[keys.INCENTIVE][[1, 4]])
