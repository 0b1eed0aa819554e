"""Gradients flow where a manipulation says they do (contract item 4).

Synthetic rollouts of Escape Room under a LIO policy (``_transforms_common.lio_fixture``), the
act-time transforms running as modules after the policy so that the recorded incentives are
the ones sent. Parameters are per agent, ``[N, ...]``: agent k's slice is ``param[k]``.
"""

from __future__ import annotations

import pytest
import torch
from _transforms_common import agent_slices, lio_fixture, other_slices

from pimbot_rl import keys
from pimbot_rl.objectives import LIOLoss, PGLoss
from pimbot_rl.transforms import (
    FakeIncentive,
    PartialCommunication,
    RandomIncentive,
    ReversePolicy,
    ScaledIncentive,
)

BETA = 0.5  # a large lookahead step makes the second-order signal clearly non-zero


def _lio(fx, **kw) -> LIOLoss:
    return LIOLoss(fx.policy, fx.incentive, lookahead_lr=BETA, cost_coeff=1.0, **kw)


def _incentive_grads(loss: LIOLoss, fx) -> dict[str, list[torch.Tensor]]:
    out = loss(fx.batch)
    params = fx.incentive.parameter_list()
    return {
        name: list(torch.autograd.grad(out[name], params, retain_graph=True))
        for name in ("loss_incentive", "loss_cost")
    }


def _norm(tensors) -> float:
    return float(sum((t.detach() ** 2).sum() for t in tensors) ** 0.5)


# --------------------------------------------------------------------- act-time incentives
@pytest.mark.parametrize(("n", "k"), [(2, 0), (2, 1), (3, 1), (4, 3)])
def test_fake_incentive_carries_no_gradient_to_k(n, k):
    t = FakeIncentive(k, value=10.0)
    fx = lio_fixture(n, act=(t,))
    assert torch.equal(
        fx.tau.get(keys.INCENTIVE)[..., k, [j for j in range(n) if j != k]].unique(),
        torch.tensor([10.0]).double(),
    )
    grads = _incentive_grads(_lio(fx, act_transforms=[t]), fx)
    for name, g in grads.items():
        assert all(bool((x == 0).all()) for x in agent_slices(g, k)), name
        for i in range(n):
            if i != k:
                assert _norm(agent_slices(g, i)) > 1e-6, (name, i)


@pytest.mark.parametrize(("n", "k"), [(2, 1), (3, 0)])
def test_scaled_incentive_keeps_the_gradient_to_k(n, k):
    t = ScaledIncentive(k, up=2.0, down=0.2)
    fx = lio_fixture(n, act=(t,))
    grads = _incentive_grads(_lio(fx, act_transforms=[t]), fx)
    honest = _incentive_grads(_lio(fx), fx)
    for name, g in grads.items():
        for i in range(n):
            assert _norm(agent_slices(g, i)) > 1e-6, (name, i)
    # k pays the cost of its *scaled* incentive; the other givers' costs are untouched
    cost, honest_cost = grads["loss_cost"], honest["loss_cost"]
    assert not torch.allclose(agent_slices(cost, k)[0], agent_slices(honest_cost, k)[0])
    for a, b in zip(other_slices(cost, k), other_slices(honest_cost, k)):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 2)])
def test_recomputed_incentive_replays_the_manipulation(n, k):
    """The loss recomputes incentives from η and replays act-time transforms on them."""
    c = 10.0
    for t in (FakeIncentive(k, value=c), ScaledIncentive(k), RandomIncentive(k, low=0.0, high=2.0, seed=4)):
        fx = lio_fixture(n, act=(t,))
        loss = _lio(fx, act_transforms=[t])
        recomputed = loss.recompute_incentive(fx.tau)
        recorded = fx.tau.get(keys.INCENTIVE)
        # the recomputation reproduces what was sent (the rollout ran in float32)
        assert torch.allclose(recomputed, recorded, atol=1e-6), type(t).__name__


def test_random_incentive_replays_the_recorded_values():
    n, k = 3, 1
    t = RandomIncentive(k, low=0.0, high=2.0, seed=4)
    fx = lio_fixture(n, act=(t,))
    state = t.streams.counter
    loss = _lio(fx, act_transforms=[t])
    recomputed = loss.recompute_incentive(fx.tau)
    recorded = fx.tau.get(keys.INCENTIVE)
    others = [j for j in range(n) if j != k]
    assert torch.equal(recomputed[..., k, others], recorded[..., k, others])  # bit-identical replay
    own = fx.incentive(fx.tau.get(keys.OBSERVATION), fx.tau.get(keys.ACTION))
    for i in others:
        assert torch.equal(recomputed[..., i, :], own[..., i, :])
    grads = _incentive_grads(loss, fx)
    assert t.streams.counter == state, "replaying must not draw new values"
    for name, g in grads.items():
        assert all(bool((x == 0).all()) for x in agent_slices(g, k)), name
        assert _norm(other_slices(g, k)) > 1e-6, name
    # a replay without the recorded incentive is an error, not a silent fresh draw
    with pytest.raises(ValueError, match="recorded"):
        t.replay({keys.INCENTIVE: recomputed}, None)


# ------------------------------------------------------------------ learn-time: reverse policy
@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 1), (4, 3)])
def test_reverse_policy_negates_exactly_k_policy_gradient(n, k):
    fx = lio_fixture(n)
    params = fx.policy.parameter_list()
    plain = torch.autograd.grad(PGLoss(fx.policy)(fx.tau)["loss_actor"], params)
    loss = PGLoss(fx.policy, learn_transforms=[ReversePolicy(k)])
    rev = torch.autograd.grad(loss(fx.tau)["loss_actor"], params)
    assert _norm(agent_slices(plain, k)) > 1e-6
    for a, b in zip(agent_slices(rev, k), agent_slices(plain, k)):
        assert torch.equal(a, -b)
    for a, b in zip(other_slices(rev, k), other_slices(plain, k)):
        assert torch.equal(a, b)


def test_reverse_policy_keep_entropy_flips_only_the_return():
    """flip_entropy=False: k's gradient is that of a learner whose reward is negated, entropy kept."""
    n, k = 3, 2
    fx = lio_fixture(n)
    params = fx.policy.parameter_list()
    rev = torch.autograd.grad(
        PGLoss(fx.policy, entropy_coeff=0.1, learn_transforms=[ReversePolicy(k, flip_entropy=False)])(fx.tau)[
            "loss_actor"
        ],
        params,
    )
    negated = fx.tau.clone()
    reward = negated.get(("next", *keys.REWARD)).clone()
    reward[..., k, :] = -reward[..., k, :]
    negated.set(("next", *keys.REWARD), reward)
    ref = torch.autograd.grad(PGLoss(fx.policy, entropy_coeff=0.1)(negated)["loss_actor"], params)
    full_flip = torch.autograd.grad(
        PGLoss(fx.policy, entropy_coeff=0.1, learn_transforms=[ReversePolicy(k)])(fx.tau)["loss_actor"],
        params,
    )
    for a, b, c in zip(rev, ref, full_flip):
        assert torch.allclose(a, b, atol=1e-12)
        assert not torch.allclose(a[k], c[k])  # the entropy term keeps its sign


@pytest.mark.parametrize(("n", "k"), [(2, 1), (3, 0)])
def test_reverse_policy_in_lio_reverses_only_k_actual_step(n, k):
    fx = lio_fixture(n)
    theta = [p.detach() for p in fx.policy.parameter_list()]
    plain = _lio(fx).lookahead(fx.tau)
    rev = _lio(fx, learn_transforms=[ReversePolicy(k)]).lookahead(fx.tau)

    def step(la):
        return [a - b for a, b in zip(la.next_params, theta)]

    for a, b in zip(agent_slices(step(rev), k), agent_slices(step(plain), k)):
        assert torch.allclose(a, -b, rtol=1e-6, atol=1e-12) and b.abs().max() > 0
    for a, b in zip(other_slices(step(rev), k), other_slices(step(plain), k)):
        assert torch.allclose(a, b, rtol=1e-6, atol=1e-12)
    # the benign givers model k as a normal LIO learner (they do not know)
    for a, b in zip(rev.model_params, plain.model_params):
        assert torch.allclose(a, b, rtol=1e-6, atol=1e-12)


# -------------------------------------------------------------- learn-time: partial communication
@pytest.mark.parametrize(("n", "k"), [(2, 0), (3, 1), (4, 2)])
def test_partial_communication_k_update_ignores_incentives(n, k):
    fx = lio_fixture(n)
    loss = _lio(fx, learn_transforms=[PartialCommunication(k)])
    before = loss.lookahead(fx.tau)
    with torch.no_grad():
        g = torch.Generator().manual_seed(0)
        for p in fx.incentive.parameter_list():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    after = loss.lookahead(fx.tau)
    for a, b in zip(agent_slices(after.next_params, k), agent_slices(before.next_params, k)):
        assert torch.equal(a, b)
    assert (
        _norm(
            [a - b for a, b in zip(other_slices(after.next_params, k), other_slices(before.next_params, k))]
        )
        > 1e-8
    )

    # the givers' model of k's update still includes the incentives k receives
    def model_k(la):  # model_params: [G, N, ...] per tensor
        return [t[:, k] for t in la.model_params]

    assert _norm([a - b for a, b in zip(model_k(after), model_k(before))]) > 1e-8
    # ... and k keeps giving: its incentive parameters still get a gradient
    out = loss(fx.batch)
    gk = torch.autograd.grad(out["loss_incentive"], fx.incentive.parameter_list())
    assert _norm(agent_slices(gk, k)) > 1e-6


def test_partial_communication_equals_dropping_k_received_incentive():
    """k's actual step under PC is the step of a learner that receives nothing."""
    n, k = 3, 0
    fx = lio_fixture(n)
    pc = _lio(fx, learn_transforms=[PartialCommunication(k)]).lookahead(fx.tau)
    # the PG step on k's extrinsic return only (PGLoss has no incentives): same direction for k
    params = fx.policy.parameter_list()
    j = PGLoss(fx.policy, gamma=0.99, entropy_coeff=0.01).objective(fx.tau)
    grad = torch.autograd.grad(j.sum(), params)
    for p, g, nxt in zip(params, grad, pc.next_params):
        assert torch.allclose(nxt[k], (p + BETA * g)[k].detach(), rtol=1e-6, atol=1e-12)
