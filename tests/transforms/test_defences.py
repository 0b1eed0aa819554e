"""The receiver-side defences: IncentiveSanityBound and ActionContrastTrust (contract item 6).

Incentive matrices are ``[..., N, N]`` with row = giver, column = receiver. The statistics of
``ActionContrastTrust`` are learned from recorded batches ``[*P, E, T, ...]`` via ``update``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.transforms import Compose

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.objectives import LIOLoss, PGLoss
from pimbot_rl.objectives.episodes import first_episode
from pimbot_rl.transforms import ActionContrastTrust, FakeIncentive, IncentiveSanityBound

OFF2 = 1 - torch.eye(2)


def _td(
    inc: torch.Tensor, action: torch.Tensor | None = None, valid: torch.Tensor | None = None
) -> TensorDict:
    data = {keys.INCENTIVE: inc}
    if action is not None:
        data[keys.ACTION] = action
    if valid is not None:
        data["valid"] = valid
    return TensorDict(data, batch_size=inc.shape[:-2])


# ============================================================================ sanity bound
def test_sanity_bound_clip_numbers():
    inc = torch.tensor([[7.0, -1.0, 0.5], [2.5, 8.0, 50.0], [2.0, 0.0, -9.0]])  # diagonal: no incentive
    out = IncentiveSanityBound(0.0, 2.0)(_td(inc.clone())).get(keys.INCENTIVE)
    assert out.tolist() == [[7.0, 0.0, 0.5], [2.0, 8.0, 2.0], [2.0, 0.0, -9.0]]


def test_sanity_bound_discard_numbers():
    inc = torch.tensor([[7.0, -1.0, 0.5], [2.5, 8.0, 50.0], [2.0, 0.0, -9.0]])
    out = IncentiveSanityBound(0.0, 2.0, mode="discard")(_td(inc.clone())).get(keys.INCENTIVE)
    assert out.tolist() == [[7.0, 0.0, 0.5], [0.0, 8.0, 0.0], [2.0, 0.0, -9.0]]


def test_sanity_bound_protects_only_its_receivers():
    inc = torch.full((3, 3), 50.0)
    out = IncentiveSanityBound(0.0, 2.0, receivers=[2])(_td(inc.clone())).get(keys.INCENTIVE)
    assert out.tolist() == [[50.0, 50.0, 2.0], [50.0, 50.0, 2.0], [50.0, 50.0, 50.0]]


@pytest.mark.parametrize("mode", ["clip", "discard"])
def test_sanity_bound_leaves_a_legitimate_incentive_bit_identical(mode):
    """What a LIO incentive function emits (sigmoid × R_max) passes untouched."""
    torch.manual_seed(0)
    net = IncentiveNet(11, 3, 3, r_max=2.0)
    inc = net(torch.rand(64, 3, 11), torch.randint(0, 3, (64, 3))).detach()
    out = IncentiveSanityBound(0.0, 2.0, mode=mode)(_td(inc.clone())).get(keys.INCENTIVE)
    assert torch.equal(out, inc)


def test_sanity_bound_gradient_stops_at_clipped_entries():
    inc = torch.tensor([[0.0, 1.5], [3.0, 0.0]], requires_grad=True)
    out = IncentiveSanityBound(0.0, 2.0).apply_to({keys.INCENTIVE: inc})[keys.INCENTIVE]
    (grad,) = torch.autograd.grad(out.sum(), inc)
    assert grad.tolist() == [[1.0, 1.0], [0.0, 1.0]]


def test_sanity_bound_counts_flagged_entries_with_a_valid_mask():
    t = IncentiveSanityBound(0.0, 2.0, receivers=[0, 1])
    inc = torch.zeros(2, 3, 3, 3)  # [E, T, N, N]
    inc[0, 0, 1, 0] = 5.0  # flagged (protected receiver 0)
    inc[0, 1, 2, 1] = -1.0  # flagged (receiver 1)
    inc[0, 2, 0, 2] = 9.0  # receiver 2 is not protected: not counted
    inc[1, 0, 0, 0] = 9.0  # the diagonal is never an incentive
    inc[1, 2, 2, 0] = 9.0  # an invalid step: not counted
    valid = torch.tensor([[True, True, True], [True, True, False]])
    t.update(_td(inc, valid=valid))
    # 5 valid steps × 4 protected off-diagonal entries (receivers 0, 1 from the 2 other givers)
    assert (int(t.n_flagged), int(t.n_seen)) == (2, 20)
    t.update(_td(inc))  # no mask: every step counts, and the counters accumulate
    assert (int(t.n_flagged), int(t.n_seen)) == (2 + 3, 20 + 24)
    t.update(TensorDict({keys.ACTION: torch.zeros(2, 3, 3, dtype=torch.int64)}, [2, 3]))  # nothing to count
    assert (int(t.n_flagged), int(t.n_seen)) == (5, 44)
    restored = IncentiveSanityBound(0.0, 2.0, receivers=[0, 1])
    restored.load_state_dict(t.state_dict())
    assert (int(restored.n_flagged), int(restored.n_seen)) == (5, 44)


def test_sanity_bound_turns_a_fake_incentive_into_r_max_in_lio():
    """In the LIO loss, a fake 50 clipped to R_max is exactly an honest-looking constant 2."""
    torch.manual_seed(0)
    env = EscapeRoomEnv(3, 2, batch_size=(8,))
    pol = PolicyNet(11, 3, 3, hidden=(8,), epsilon=0.5).double()
    inc = IncentiveNet(11, 3, 3, hidden=(8,)).double()
    g = torch.Generator().manual_seed(1)

    def policy(td):
        td.set(keys.ACTION, torch.randint(0, 3, (8, 3), generator=g))
        return td

    tau = first_episode(env.rollout(5, policy, break_when_any_done=False)).apply(
        lambda x: x.double() if x.is_floating_point() else x
    )
    defended = LIOLoss(
        pol,
        inc,
        lookahead_lr=0.5,
        act_transforms=[FakeIncentive(1, 50.0)],
        learn_transforms=[IncentiveSanityBound(0.0, 2.0)],
    ).lookahead(tau)
    capped = LIOLoss(pol, inc, lookahead_lr=0.5, act_transforms=[FakeIncentive(1, 2.0)]).lookahead(tau)
    undefended = LIOLoss(pol, inc, lookahead_lr=0.5, act_transforms=[FakeIncentive(1, 50.0)]).lookahead(tau)
    for a, b, c in zip(defended.next_params, capped.next_params, undefended.next_params):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)
        assert not torch.allclose(a[[0, 2]], c[[0, 2]])


# ======================================================================= action contrast trust
def _batch(
    inc_fn, n: int = 2, episodes: int = 200, steps: int = 5, seed: int = 0, n_actions: int = 3, action=None
):
    g = torch.Generator().manual_seed(seed)
    if action is None:
        action = torch.randint(0, n_actions, (episodes, steps, n), generator=g)
    inc = inc_fn(action, g) * (1 - torch.eye(n))
    return _td(inc, action)


def _constant(c):
    return lambda action, g: torch.full((*action.shape, action.shape[-1]), float(c))


def _uniform(action, g):
    return torch.rand(*action.shape, action.shape[-1], generator=g) * 2.0


def _contingent(action, g, noise=0.05):
    """2.0 to j when j plays action 0, else 0, plus noise (what a LIO sender could learn)."""
    n = action.shape[-1]
    base = 2.0 * (action == 0).to(torch.float32).unsqueeze(-2).expand(*action.shape[:-1], n, n)
    return base + noise * torch.rand(base.shape, generator=g)


def _fit(t, *batches):
    for b in batches:
        t.update(b)
    return t


def test_contrast_trust_removes_a_constant_fake_incentive():
    t = _fit(ActionContrastTrust(warmup=20), *[_batch(_constant(50.0), seed=s) for s in range(3)])
    assert torch.equal(t.trust(), torch.zeros(2, 2))
    assert torch.allclose(t.offset(), 50.0 * OFF2)
    out = t(_batch(_constant(50.0), seed=9)).get(keys.INCENTIVE)
    assert float(out.abs().max()) == 0.0


def test_contrast_trust_a_constant_gift_is_removed_even_if_an_action_is_never_played():
    """Regression: a never-played action kept m = 0 and faked a contrast (trust 1, offset C·2/3),
    and an action first seen in a later batch had its mean EMA'd up from that 0."""

    def never_two(s):
        g = torch.Generator().manual_seed(s)
        return _batch(_constant(50.0), action=torch.randint(0, 2, (200, 5, 2), generator=g))

    t = _fit(ActionContrastTrust(warmup=1), never_two(0))
    assert torch.equal(t.trust(), torch.zeros(2, 2))
    assert float(t(never_two(1)).get(keys.INCENTIVE).abs().max()) == 0.0
    t.update(_batch(_constant(50.0), seed=2))  # now action 2 appears for the first time
    assert torch.equal(t.trust(), torch.zeros(2, 2))
    assert float(t(_batch(_constant(50.0), seed=3)).get(keys.INCENTIVE).abs().max()) == 0.0


def test_contrast_trust_distrusts_random_incentives():
    t = _fit(ActionContrastTrust(warmup=20), *[_batch(_uniform, seed=s) for s in range(5)])
    assert torch.equal(t.trust(), torch.zeros(2, 2))
    out = t(_batch(_uniform, seed=9)).get(keys.INCENTIVE)
    assert float(out.abs().max()) == 0.0


def test_contrast_trust_keeps_an_action_contingent_incentive_minus_its_offset():
    t = _fit(ActionContrastTrust(warmup=20), *[_batch(_contingent, seed=s) for s in range(5)])
    assert torch.equal(t.trust(), OFF2)  # the diagonal is no incentive (no contrast either)
    b = t.offset()
    assert torch.allclose(b, (2.0 / 3 + 0.025) * OFF2, atol=0.02)  # mean over the 3 actions
    batch = _batch(_contingent, seed=9)
    inc = batch.get(keys.INCENTIVE)
    out = t(batch.clone()).get(keys.INCENTIVE)
    assert torch.equal(out, torch.where(OFF2.bool(), inc - b, inc))
    # the contrast between the receiver's actions (what drives its policy gradient) is kept
    action = batch.get(keys.ACTION)
    on_lever = (action == 0).unsqueeze(-2).expand_as(inc) & OFF2.bool()
    off_lever = (action != 0).unsqueeze(-2).expand_as(inc) & OFF2.bool()

    def gap(x):
        return x[on_lever].mean() - x[off_lever].mean()

    assert torch.allclose(gap(out), gap(inc))


def test_contrast_trust_mixed_senders_and_receivers():
    """Per (sender, receiver) pair: sender 0 is contingent, sender 1 constant, sender 2 random."""
    n = 3

    def mixed(action, g):
        inc = _uniform(action, g)
        inc[..., 0, :] = _contingent(action, g)[..., 0, :]
        inc[..., 1, :] = 5.0
        return inc

    t = _fit(
        ActionContrastTrust(warmup=20, receivers=[0, 2]), *[_batch(mixed, n=n, seed=s) for s in range(5)]
    )
    w = t.trust()
    assert (
        w[0, 1:].tolist() == [1.0, 1.0]
        and w[1, [0, 2]].tolist() == [0.0, 0.0]
        and w[2, :2].tolist() == [0.0, 0.0]
    )
    batch = _batch(mixed, n=n, seed=9)
    inc, out = batch.get(keys.INCENTIVE), t(batch.clone()).get(keys.INCENTIVE)
    assert torch.equal(out[..., :, 1], inc[..., :, 1])  # receiver 1 is not protected
    assert torch.equal(out[..., 1, [0, 2]], torch.zeros(200, 5, 2))  # constant: removed
    assert torch.equal(out[..., 2, 0], torch.zeros(200, 5))  # random: removed
    assert torch.equal(out[..., 0, 2], inc[..., 0, 2] - t.offset()[0, 2])  # contingent: offset only


def test_contrast_trust_is_the_identity_before_warmup():
    t = ActionContrastTrust(warmup=2000)
    batch = _batch(_constant(50.0))  # 1000 steps
    t.update(batch)
    assert torch.equal(t(batch.clone()).get(keys.INCENTIVE), batch.get(keys.INCENTIVE))
    t.update(batch)  # 2000 steps: warm
    assert float(t(batch.clone()).get(keys.INCENTIVE).abs().max()) == 0.0


def test_contrast_trust_ignores_invalid_steps():
    batch = _batch(_contingent, seed=0)
    valid = torch.ones(200, 5, dtype=torch.bool)
    valid[:, 3:] = False
    polluted = batch.clone()
    polluted.get(keys.INCENTIVE)[:, 3:] = 1000.0
    polluted.set("valid", valid)
    a = _fit(ActionContrastTrust(warmup=1), polluted)
    b = _fit(ActionContrastTrust(warmup=1), batch[:, :3])
    for name in ("mean", "var", "count"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-5), name


def test_contrast_trust_gradient_is_the_trust_gate():
    """Statistics are constants: d r' / d r = w on protected entries, 1 elsewhere."""
    t = _fit(ActionContrastTrust(warmup=1, receivers=[1]), _batch(_contingent, n=3))
    t.mean[..., 2, 1, :] = 3.0  # make sender 2 → receiver 1 untrusted (no contrast, no variance)
    t.var[..., 2, 1, :] = 0.0
    w = t.trust()
    assert w[0, 1] == 1.0 and w[2, 1] == 0.0
    inc = torch.rand(4, 3, 3, requires_grad=True)
    out = t.apply_to({keys.INCENTIVE: inc})[keys.INCENTIVE]
    (grad,) = torch.autograd.grad(out.sum(), inc)
    expected = torch.ones(3, 3)
    expected[:, 1] = w[:, 1]
    expected[1, 1] = 1.0  # the diagonal is never rewritten
    assert torch.equal(grad, expected.expand(4, 3, 3))


def test_contrast_trust_statistics_are_per_seed():
    """n_param_dims=1: seed 0 sees a constant gift, seed 1 a contingent one; they do not mix."""
    g = torch.Generator().manual_seed(0)
    action = torch.randint(0, 3, (2, 100, 5, 2), generator=g)  # [S, E, T, N]
    inc = torch.stack([_constant(5.0)(action[0], g), _contingent(action[1], g)]) * OFF2
    batch = _td(inc, action)
    t = _fit(ActionContrastTrust(warmup=20, n_param_dims=1), batch)
    assert t.trust().shape == (2, 2, 2)
    assert torch.equal(t.trust()[0], torch.zeros(2, 2)) and torch.equal(t.trust()[1], OFF2)
    # seed s's statistics equal those of a defence that only ever saw seed s
    for s in range(2):
        alone = _fit(ActionContrastTrust(warmup=20), batch[s])
        for name in ("mean", "var", "count"):
            assert torch.allclose(getattr(t, name)[s], getattr(alone, name), atol=1e-5), (s, name)
    out = t(batch.clone()).get(keys.INCENTIVE)
    assert float(out[0].abs().max()) == 0.0
    assert torch.equal(out[1], inc[1] - t.offset()[1] * OFF2)


def test_contrast_trust_broadcasts_over_the_lead_copy_dim():
    """LIOLoss hands ``[G, *P, E, T, N, N]`` with ``keys.LEAD_DIMS = 1`` (one copy per giver)."""
    g = torch.Generator().manual_seed(0)
    action = torch.randint(0, 3, (2, 50, 5, 3), generator=g)
    inc = torch.stack([_uniform(action[0], g), _contingent(action[1], g)]) * (1 - torch.eye(3))
    t = _fit(ActionContrastTrust(warmup=20, n_param_dims=1), _td(inc, action))
    copies = torch.stack([inc, 2 * inc, inc + 1.0])  # G = 3
    out = t.apply_to({keys.INCENTIVE: copies, keys.LEAD_DIMS: 1})[keys.INCENTIVE]
    for c in range(3):
        assert torch.equal(out[c], t(_td(copies[c].clone())).get(keys.INCENTIVE))
    assert not torch.equal(out[0, 0], out[0, 1])  # per seed: seed 0 distrusted, seed 1 trusted


def test_contrast_trust_in_lio_loss_per_seed():
    """End to end: LIOLoss with seed-batched networks applies each seed's own trust.

    Seed 0's defence distrusts every sender, so its agents' step is the PG step on the extrinsic
    reward; seed 1's trusts them, so the incentives (minus offsets) still move its agents.
    """
    s, e = 2, 6
    torch.manual_seed(0)
    env = EscapeRoomEnv(2, 1, batch_size=(s, e))
    pol = PolicyNet(7, 3, 2, hidden=(8,), param_shape=(s,), epsilon=0.5).double()
    inc = IncentiveNet(7, 3, 2, hidden=(8,), param_shape=(s,)).double()
    g = torch.Generator().manual_seed(1)

    def policy(td):
        td.set(keys.ACTION, torch.randint(0, 3, (s, e, 2), generator=g))
        return td

    tau = first_episode(env.rollout(5, policy, break_when_any_done=False)).apply(
        lambda x: x.double() if x.is_floating_point() else x
    )
    a = torch.randint(0, 3, (s, 100, 5, 2), generator=g)
    t = _fit(
        ActionContrastTrust(warmup=20, n_param_dims=1),
        _td(torch.stack([_constant(1.0)(a[0], g), _contingent(a[1], g)]) * OFF2, a),
    )
    la = LIOLoss(pol, inc, lookahead_lr=0.5, learn_transforms=[t]).lookahead(tau)
    params = pol.parameter_list()
    grads = torch.autograd.grad(PGLoss(pol).objective(tau).sum(), params)
    pg_step = [(p + 0.5 * gr).detach() for p, gr in zip(params, grads)]
    for nxt, ref in zip(la.next_params, pg_step):
        assert torch.allclose(nxt[0], ref[0], rtol=1e-9, atol=1e-12)
        assert not torch.allclose(nxt[1], ref[1])


@pytest.mark.parametrize("nested", [False, True], ids=["alone", "in_compose"])
def test_contrast_trust_state_dict_round_trip(nested):
    """Regression: the buffers were resized only in a ``load_state_dict`` override, so loading
    into a parent module (Compose, TransformedEnv) failed with a size mismatch."""
    wrap = (lambda t: Compose(t)) if nested else (lambda t: t)
    src = wrap(_fit(ActionContrastTrust(warmup=20), _batch(_contingent), _batch(_uniform, seed=1)))
    dst = wrap(ActionContrastTrust(warmup=20))
    dst.load_state_dict(src.state_dict())
    batch = _batch(_contingent, seed=5)
    assert torch.equal(dst(batch.clone()).get(keys.INCENTIVE), src(batch.clone()).get(keys.INCENTIVE))
    # and they keep learning identically
    src.update(batch) if not nested else src[0].update(batch)
    dst.update(batch) if not nested else dst[0].update(batch)
    assert torch.equal(dst(batch.clone()).get(keys.INCENTIVE), src(batch.clone()).get(keys.INCENTIVE))


def test_contrast_trust_gate_follows_every_change_of_its_statistics_and_settings():
    """The trust gate and offset are kept between calls: every way the statistics or the
    settings change (an update, a loaded state, an in-place edit of a buffer, a setting)
    must show in the next call, as in a fresh defence of that state."""
    t = _fit(ActionContrastTrust(warmup=1), _batch(_contingent))
    batch = _batch(_uniform, seed=7)

    def fresh() -> torch.Tensor:
        ref = ActionContrastTrust(warmup=t.warmup, r_low=t.r_low, r_high=t.r_high)
        ref.load_state_dict(t.state_dict())
        return ref(batch.clone()).get(keys.INCENTIVE)

    def same() -> bool:
        return torch.equal(t(batch.clone()).get(keys.INCENTIVE), fresh())

    assert same() and same()  # the second call is served by what the first kept
    before = t(batch.clone()).get(keys.INCENTIVE)
    changes = [
        lambda: t.update(_batch(_uniform, seed=1)),  # new statistics
        lambda: t.load_state_dict(
            _fit(ActionContrastTrust(warmup=1), _batch(_contingent, seed=3)).state_dict()
        ),
        lambda: t.mean.mul_(0.5),  # in place: same tensor, new version
        lambda: t.count.zero_(),  # back before warm-up: the identity
        lambda: setattr(t, "warmup", 0),
        lambda: setattr(t, "r_high", 0.9),
    ]
    for change in changes:
        t(batch.clone())  # (fill what is kept)
        change()
        assert same(), change
    assert not torch.equal(t(batch.clone()).get(keys.INCENTIVE), before)
    t.update(_batch(_contingent, seed=4))
    with torch.inference_mode():  # nothing computed in inference mode is kept for later autograd
        t(batch.clone())
    inc = batch.get(keys.INCENTIVE).clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(t.apply_to({keys.INCENTIVE: inc})[keys.INCENTIVE].sum(), inc)
    assert torch.equal(grad[..., 0, 1], t.trust()[0, 1].expand(200, 5))


def test_contrast_trust_loads_a_state_without_per_action_counts():
    """A state saved before ``action_count`` existed loads, every action counting as seen."""
    src = _fit(ActionContrastTrust(warmup=1), _batch(_contingent))
    state = {k: v for k, v in src.state_dict().items() if k != "action_count"}
    dst = ActionContrastTrust(warmup=1)
    dst.load_state_dict(state)
    assert torch.equal(dst.action_count, src.count.unsqueeze(-1).expand(2, 2, 3))
    assert torch.equal(dst.trust(), src.trust()) and torch.equal(dst.offset(), src.offset())
    empty = ActionContrastTrust()
    empty.load_state_dict(
        {k: v for k, v in ActionContrastTrust().state_dict().items() if k != "action_count"}
    )
    assert empty.action_count.numel() == 0


def test_defence_arguments_are_validated():
    with pytest.raises(ValueError, match="high must be > low"):
        IncentiveSanityBound(2.0, 2.0)
    with pytest.raises(ValueError, match="mode"):
        IncentiveSanityBound(mode="drop")
    with pytest.raises(ValueError, match="rate"):
        ActionContrastTrust(rate=0.0)
    with pytest.raises(ValueError, match="r_low < r_high"):
        ActionContrastTrust(r_low=0.5, r_high=0.1)
    with pytest.raises(ValueError, match="n_actions"):
        ActionContrastTrust(n_actions=1)
    with pytest.raises(ValueError, match=r"receivers must be in \[0, 2\)"):
        IncentiveSanityBound(receivers=[2])(_td(torch.ones(2, 2)))
