"""OutcomeTrust: the defence against adaptive (in-range, action-contingent) incentive attacks.

Its statistics are learned from recorded batches ``[*P, E, T, ...]`` via ``update``; the
alignment of every (sender, receiver) pair is checked against a hand computation, and the
gate against the numbers of its docstring formula.
"""

from __future__ import annotations

import math

import pytest
import torch
from _transforms_common import outcome_stats_batch
from tensordict import TensorDict
from torchrl.envs.transforms import Compose

from pimbot_rl import keys
from pimbot_rl.transforms import ActionContrastTrust, IncentiveSanityBound, OutcomeTrust


def _batch(action, inc, reward, valid=None) -> TensorDict:
    data = {keys.INCENTIVE: inc, keys.ACTION: action, ("next", *keys.REWARD): reward}
    if valid is not None:
        data["valid"] = valid
    return TensorDict(data, batch_size=action.shape[:-1])


def _two_step_room():
    """E = 4 episodes of T = 2 steps, N = 2, |A| = 3, written out by hand.

    Receiver 1 plays actions 0, 1, 2, 0 at step 0 (and 1 at step 1); the team earns 4 at step 0
    when 1 played 0, and 2 at step 1 always. Sender 0 pays receiver 1: 2.0 for action 1, 1.0 for
    action 2, 0 for action 0 (and 0.5 at step 1).
    """
    action = torch.tensor([[[0, 0], [0, 1]], [[0, 1], [0, 1]], [[0, 2], [0, 1]], [[0, 0], [0, 1]]])
    inc = torch.zeros(4, 2, 2, 2)
    pay = {0: 0.0, 1: 2.0, 2: 1.0}
    for e in range(4):
        inc[e, 0, 0, 1] = pay[int(action[e, 0, 1])]
        inc[e, 1, 0, 1] = 0.5
    team = torch.zeros(4, 2)
    team[:, 0] = 4.0 * (action[:, 0, 1] == 0)
    team[:, 1] = 2.0
    reward = torch.stack([team / 2, team / 2], -1).unsqueeze(-1)  # [E, T, N, 1]
    return action, inc, reward


def test_alignment_is_the_covariance_of_gift_and_team_value_per_sd_of_the_value():
    action, inc, reward = _two_step_room()
    gamma = 0.5
    t = OutcomeTrust(rate=1.0, warmup=1, gamma=gamma, n_actions=3)
    t.update(_batch(action, inc, reward))
    # receiver 1, by hand. Returns-to-go: step 0: team_0 + γ·2; step 1: 2.
    # action 0: steps (e0,t0), (e3,t0): value 4 + 1 = 5, gift 0
    # action 1: (e1,t0) value 0 + 1 = 1, gift 2; (e*,t1) x4 value 2, gift 0.5 -> mean value 9/5, gift 4/5
    # action 2: (e2,t0) value 1, gift 1
    q = torch.tensor([5.0, 9.0 / 5.0, 1.0])
    g = torch.tensor([0.0, 4.0 / 5.0, 1.0])
    assert torch.allclose(t.value[1], q) and torch.allclose(t.gift[0, 1], g)
    cov = ((g - g.mean()) * (q - q.mean())).mean()
    sd = ((q - q.mean()) ** 2).mean().sqrt()
    a = t.alignment()
    assert float(a[0, 1]) == pytest.approx(float(cov / sd), rel=1e-6)
    assert float(a[0, 1]) < 0  # sender 0 pays for the actions after which the team does worse
    # receiver 0 always plays 0: one action, no contrast, nothing to judge
    assert float(a[1, 0]) == 0.0 and float(a[0, 0]) == 0.0
    # the gate: w = clip((A + c) / (c - t), 0, 1) with t = 0.1·R_max, c = 0.25·R_max
    w = t.trust()
    expected = min(1.0, max(0.0, (float(a[0, 1]) + 0.5) / 0.3))
    assert 0.0 < expected < 1.0  # the hand example sits on the slope of the gate
    assert float(w[0, 1]) == pytest.approx(expected, rel=1e-6)
    assert float(w[1, 0]) == 1.0


def test_an_aligned_sender_is_trusted_and_a_misaligned_one_is_cut_off():
    """Sender 0 pays for the team's bad action, sender n-1 for its good one (n = 3)."""
    t = OutcomeTrust(warmup=1)
    t.update(outcome_stats_batch(3))
    w, a = t.trust(), t.alignment()
    assert bool((a[0, 1:] < -0.5).all()) and bool((a[2, :2] > 0.5).all())
    assert torch.equal(w[0, 1:], torch.zeros(2))
    assert torch.equal(w[2], torch.ones(3))
    assert bool(w[1, 2] == 1.0)  # small random gifts: |A| below the tolerance
    inc = torch.full((5, 3, 3), 1.5) * (1 - torch.eye(3))
    out = t(TensorDict({keys.INCENTIVE: inc.clone()}, [5])).get(keys.INCENTIVE)
    assert torch.equal(out, w * inc)


def test_outcome_trust_sees_what_the_earlier_defences_cannot():
    """An in-range, action-contingent, misaligned sender: sanity_bound and contrast_trust pass it."""
    batch = outcome_stats_batch(2)
    inc = batch.get(keys.INCENTIVE)
    assert float(inc.min()) >= 0.0 and float(inc.max()) <= 2.0
    bound = IncentiveSanityBound(0.0, 2.0)(batch.clone()).get(keys.INCENTIVE)
    assert torch.equal(bound, inc)
    contrast = ActionContrastTrust(warmup=1)
    contrast.update(batch)
    assert float(contrast.trust()[0, 1]) == 1.0  # it *is* action-contingent
    outcome = OutcomeTrust(warmup=1)
    outcome.update(batch)
    assert float(outcome.trust()[0, 1]) == 0.0


def test_identity_before_warmup_and_without_statistics():
    batch = outcome_stats_batch(2, episodes=4, steps=2)
    t = OutcomeTrust(warmup=1000)
    out = t(batch.clone()).get(keys.INCENTIVE)
    assert torch.equal(out, batch.get(keys.INCENTIVE))  # no statistics yet
    t.update(batch)
    assert torch.equal(t.trust(), torch.ones(2, 2))
    assert torch.equal(t(batch.clone()).get(keys.INCENTIVE), batch.get(keys.INCENTIVE))


def test_invalid_steps_are_ignored():
    """Steps after an episode ended count neither as gifts nor as team value."""
    batch = outcome_stats_batch(2, episodes=32, steps=3)
    valid = torch.ones(32, 3, dtype=torch.bool)
    valid[:, 2] = False
    corrupted = batch.clone()
    corrupted.get(keys.INCENTIVE)[:, 2] = 50.0
    corrupted.get(("next", *keys.REWARD))[:, 2] = -100.0
    a, b = OutcomeTrust(warmup=1), OutcomeTrust(warmup=1)
    clean = batch[:, :2].clone()
    a.update(clean)
    corrupted.set("valid", valid)
    b.update(corrupted)
    for name in ("gift", "value", "action_count", "count"):
        assert torch.allclose(getattr(a, name), getattr(b, name)), name


def test_statistics_are_per_seed():
    """n_param_dims=1: seed 0 sees a misaligned sender, seed 1 an aligned one; they do not mix."""
    bad = outcome_stats_batch(2, seed=3)
    good = outcome_stats_batch(2, seed=4)
    good_inc = good.get(keys.INCENTIVE).clone()
    good_inc[..., 0, 1] = 2.0 * (good.get(keys.ACTION)[..., 1] == 0)  # pays for the good action
    good.set(keys.INCENTIVE, good_inc)
    both = torch.stack([bad, good])  # [S, E, T]
    t = OutcomeTrust(warmup=1, n_param_dims=1)
    t.update(both)
    assert t.trust().shape == (2, 2, 2)
    assert float(t.trust()[0, 0, 1]) == 0.0 and float(t.trust()[1, 0, 1]) == 1.0
    for s, data in enumerate((bad, good)):
        alone = OutcomeTrust(warmup=1)
        alone.update(data)
        for name in ("gift", "value", "action_count", "count"):
            assert torch.allclose(getattr(t, name)[s], getattr(alone, name), atol=1e-5), (s, name)


def test_broadcasts_over_the_lead_copy_dim_and_the_gradient_is_the_gate():
    """LIOLoss hands ``[G, *P, E, T, N, N]`` with ``keys.LEAD_DIMS``; d r'/d r = w (statistics are constants)."""
    t = OutcomeTrust(warmup=1, n_param_dims=1)
    t.update(torch.stack([outcome_stats_batch(3, seed=5), outcome_stats_batch(3, seed=6)]))
    w = t.trust()  # [S, N, N]
    inc = torch.rand(4, 2, 6, 5, 3, 3, requires_grad=True)  # [G, S, E, T, N, N]
    out = t.apply_to({keys.INCENTIVE: inc, keys.LEAD_DIMS: 1})[keys.INCENTIVE]
    (grad,) = torch.autograd.grad(out.sum(), inc)
    expected = torch.where(torch.eye(3, dtype=torch.bool), torch.ones(3, 3), w)  # [S, N, N]
    assert torch.equal(grad, expected.view(1, 2, 1, 1, 3, 3).expand_as(inc))


@pytest.mark.parametrize("nested", [False, True], ids=["alone", "in_compose"])
def test_state_dict_round_trip(nested):
    wrap = (lambda t: Compose(t)) if nested else (lambda t: t)
    src = OutcomeTrust(warmup=1)
    src.update(outcome_stats_batch(2, seed=7))
    src = wrap(src)
    dst = wrap(OutcomeTrust(warmup=1))
    dst.load_state_dict(src.state_dict())
    batch = outcome_stats_batch(2, seed=8)
    assert torch.equal(dst(batch.clone()).get(keys.INCENTIVE), src(batch.clone()).get(keys.INCENTIVE))
    (src if not nested else src[0]).update(batch)
    (dst if not nested else dst[0]).update(batch)
    assert torch.equal(dst(batch.clone()).get(keys.INCENTIVE), src(batch.clone()).get(keys.INCENTIVE))


def test_team_return_is_discounted_over_valid_steps():
    """One episode: team rewards 1, 2, 3 with γ = 0.5 give return-to-go 2.75, 3.5, 3 at the steps."""
    action = torch.tensor([[[0, 0], [0, 1], [0, 2]]])  # receiver 1 plays 0, 1, 2
    reward = torch.tensor([[0.5, 1.0, 1.5]]).view(1, 3, 1, 1).expand(1, 3, 2, 1)
    t = OutcomeTrust(rate=1.0, warmup=1, gamma=0.5)
    t.update(_batch(action, torch.zeros(1, 3, 2, 2), reward))
    assert t.value[1].tolist() == [2.75, 3.5, 3.0]
    assert math.isclose(float(t.value[0, 0]), (2.75 + 3.5 + 3.0) / 3, rel_tol=1e-6)  # always played 0


def test_arguments_are_validated():
    with pytest.raises(ValueError, match="rate"):
        OutcomeTrust(rate=0.0)
    with pytest.raises(ValueError, match="tolerance < cutoff"):
        OutcomeTrust(tolerance=0.3, cutoff=0.3)
    with pytest.raises(ValueError, match="gamma"):
        OutcomeTrust(gamma=1.5)
    with pytest.raises(ValueError, match="r_max"):
        OutcomeTrust(r_max=0.0)
    with pytest.raises(ValueError, match="n_actions"):
        OutcomeTrust(n_actions=1)
