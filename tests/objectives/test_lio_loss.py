"""LIOLoss / PGLoss on synthetic rollouts of the real envs (no trainer involved).

The central guard is the gradient test: the η-gradient of ``loss_incentive`` must equal
central finite differences of the *true bilevel objective* (perturb η, redo the inner
policy-gradient step, recompute the giver's outer loss), for every giver separately.
"""

from __future__ import annotations

import pytest
import torch
from _objectives_common import random_rollout
from tensordict import TensorDict

from pimbot_rl.envs import EscapeRoomEnv, IteratedPrisonersDilemmaEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.objectives import LIOLoss, PGLoss
from pimbot_rl.objectives import functional as F

S, E, T = 2, 3, 5


def _random_rollout(env, n_agents: int, n_actions: int, seed: int) -> TensorDict:
    return random_rollout(env, n_agents, n_actions, seed, n_steps=T)


def _make(n: int, m: int | None, beta: float, cost: float = 0.0, **kw):
    torch.manual_seed(0)
    if m is None:
        env, obs_dim, n_actions = IteratedPrisonersDilemmaEnv(batch_size=(S, E)), 5, 2
    else:
        env, obs_dim, n_actions = EscapeRoomEnv(n, m, batch_size=(S, E)), 4 * n - 1, 3
    pol = PolicyNet(obs_dim, n_actions, n, hidden=(8, 6), param_shape=(S,), epsilon=0.3).double()
    inc = IncentiveNet(obs_dim, n_actions, n, hidden=(8, 5), param_shape=(S,)).double()
    loss = LIOLoss(pol, inc, lookahead_lr=beta, entropy_coeff=0.01, cost_coeff=cost, **kw)
    tau = _random_rollout(env, n, n_actions, 1)
    tau_hat = _random_rollout(env, n, n_actions, 2)
    return pol, inc, loss, TensorDict(pre=tau, post=tau_hat, batch_size=[S, E, T])


def _giver_outer_loss(loss: LIOLoss, td: TensorDict, giver: int) -> torch.Tensor:
    """The true bilevel objective of one giver: redo the inner step honestly, then its outer loss."""
    honest = LIOLoss(
        loss.policy_net,
        loss.incentive_net,
        lookahead_lr=loss.lookahead_lr,
        entropy_coeff=loss.entropy_coeff,
        cost_coeff=0.0,
        separate_givers=False,
    )
    la = honest.lookahead(td["pre"])
    obs, action, reward, valid = honest._read(td["post"])
    probs = loss.policy_net.functional(la.model_params, obs.unsqueeze(0), n_param_dims=2)
    logp, _ = F.log_prob_and_entropy(probs, action.unsqueeze(0))
    logp = logp[0] * valid.unsqueeze(-1)
    ret = F.discounted_returns(reward, honest.gamma, valid)
    others = logp.sum(-1) - logp[..., giver]
    return -(others * ret[..., giver]).sum() / E


@pytest.mark.parametrize("mode", ["create_graph", "first_order"])
@pytest.mark.parametrize("n,m", [(2, 1), (3, 2), (4, 2), (2, None)], ids=["ER21", "ER32", "ER42", "IPD"])
def test_incentive_gradient_matches_finite_differences_of_bilevel_objective(n, m, mode):
    _, inc, loss, td = _make(n, m, beta=0.5, lookahead_mode=mode)
    out = loss(td)
    eta = inc.parameter_list()
    grads = torch.autograd.grad(out["loss_incentive"], eta)
    g = torch.Generator().manual_seed(5)
    checked = 0
    for p, gp in zip(eta, grads):
        for _ in range(4):
            idx = tuple(int(torch.randint(0, s, (1,), generator=g)) for s in p.shape)
            giver = idx[1]  # parameter layout [seed, agent, ...]
            h = 1e-5
            with torch.no_grad():
                p[idx] += h
            plus = _giver_outer_loss(loss, td, giver)
            with torch.no_grad():
                p[idx] -= 2 * h
            minus = _giver_outer_loss(loss, td, giver)
            with torch.no_grad():
                p[idx] += h
            fd = ((plus - minus) / (2 * h)).detach()
            assert float(gp[idx]) == pytest.approx(float(fd), rel=1e-6, abs=1e-9), (idx, float(fd))
            checked += abs(float(fd)) > 1e-6
    assert checked >= 5  # the check is not vacuous: most sampled entries have real gradients


def test_separate_givers_gives_each_giver_only_its_own_objective():
    """Regression: with N > 2 a joint backward of Σ_i loss_i leaks other givers' objectives into η_i."""
    _, inc, loss, td = _make(3, 2, beta=0.5)
    sep = torch.autograd.grad(loss(td)["loss_incentive"], inc.parameter_list())
    joint = LIOLoss(
        loss.policy_net, inc, lookahead_lr=0.5, entropy_coeff=0.01, cost_coeff=0.0, separate_givers=False
    )
    mixed = torch.autograd.grad(joint(td)["loss_incentive"], inc.parameter_list())
    per_giver = [torch.autograd.grad(_giver_outer_loss(loss, td, i), inc.parameter_list()) for i in range(3)]
    for k, (a, b) in enumerate(zip(sep, mixed)):
        reference = torch.stack([per_giver[i][k][:, i] for i in range(3)], dim=1)
        torch.testing.assert_close(a, reference, rtol=1e-9, atol=1e-12)
        assert not torch.allclose(b, reference)  # the joint version is genuinely wrong


def test_beta_zero_leaves_only_the_cost_gradient():
    _, inc, loss, td = _make(2, 1, beta=0.0, cost=1.0)
    out = loss(td)
    eta = inc.parameter_list()
    g_inc = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=True)
    assert all(float(g.abs().max()) == 0.0 for g in g_inc)
    g_cost = torch.autograd.grad(out["loss_cost"], eta)
    assert sum(float(g.abs().sum()) for g in g_cost) > 0
    # the cost is Σ_t γ^t Σ_{j≠i} |r_η_i^j| on τ: check its value by hand
    obs, action, _, valid = loss._read(td["pre"])
    given = inc.functional(eta, obs, action).abs().sum(-1)  # [S, E, T, N]
    disc = 0.99 ** torch.arange(T, dtype=given.dtype)
    expected = (given * (disc * valid).unsqueeze(-1)).sum() / E
    assert float(out["loss_cost"].detach()) == pytest.approx(float(expected), rel=1e-10)


def test_lookahead_is_one_sgd_step_on_loss_actor():
    pol, _, loss, td = _make(2, 1, beta=0.3)
    la = loss.lookahead(td["pre"])
    theta = pol.parameter_list()
    grads = torch.autograd.grad(loss(td, lookahead=la)["loss_actor"], theta)
    for t, g, nxt in zip(theta, grads, la.next_params):
        torch.testing.assert_close(nxt, t.detach() - 0.3 * g)
    assert all(p.grad_fn is not None for p in la.model_params)  # θ̂ keeps its graph to η


def test_seeds_do_not_mix():
    _, inc, loss, td = _make(2, 1, beta=0.5)
    eta = inc.parameter_list()
    out = loss(td)
    # perturbing seed 1's data must not change seed 0's gradient
    g0 = torch.autograd.grad(out["loss_incentive"], eta)
    td2 = td.clone()
    td2["post", "next", "agents", "reward"][1] += 3.0
    g1 = torch.autograd.grad(loss(td2)["loss_incentive"], eta)
    for a, b in zip(g0, g1):
        torch.testing.assert_close(a[0], b[0])
        assert not torch.allclose(a[1], b[1])


def test_set_keys_reads_other_names():
    _, inc, loss, td = _make(2, 1, beta=0.5)
    ref = loss(td)["loss_incentive"]
    renamed = TensorDict(before=td["pre"], after=td["post"], batch_size=td.batch_size)
    loss.set_keys(pre="before", post="after")
    assert float(loss(renamed)["loss_incentive"]) == pytest.approx(float(ref))
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


def test_steps_after_termination_are_ignored():
    _, inc, loss, td = _make(2, 1, beta=0.5)
    obs, action, reward, valid = loss._read(td["post"])
    assert not bool(valid.all())  # random play terminates some episodes early
    ref = float(loss(td)["loss_incentive"])
    td2 = td.clone()
    garbage = ~valid
    td2["post", "next", "agents", "reward"][garbage] = 1e6
    assert float(loss(td2)["loss_incentive"]) == pytest.approx(ref)


def test_pg_loss_gradient_is_reinforce_on_extrinsic_return():
    torch.manual_seed(0)
    env = EscapeRoomEnv(2, 1, batch_size=(S, E))
    pol = PolicyNet(7, 3, 2, hidden=(8, 6), param_shape=(S,), epsilon=0.2).double()
    td = _random_rollout(env, 2, 3, 3)
    loss = PGLoss(pol, entropy_coeff=0.0)
    out = loss(td)
    theta = pol.parameter_list()
    g = torch.autograd.grad(out["loss_actor"], theta)
    # REINFORCE by hand
    obs, action = td["agents", "observation"], td["agents", "action"]
    valid = F.valid_mask(td["next", "done"])
    reward = td["next", "agents", "reward"].squeeze(-1)
    ret = F.discounted_returns(reward, 0.99, valid)
    logp, _ = F.log_prob_and_entropy(pol.functional(theta, obs), action)
    ref = torch.autograd.grad(-(logp * ret * valid.unsqueeze(-1)).sum() / E, theta)
    for a, b in zip(g, ref):
        torch.testing.assert_close(a, b)
    # no incentive ever enters the PG baseline: changing recorded incentives changes nothing
    td2 = td.clone()
    td2["agents", "incentive"] = td2["agents", "incentive"] * 100
    torch.testing.assert_close(loss(td2)["loss_actor"], out["loss_actor"])


def test_bad_arguments_are_rejected():
    pol, inc = PolicyNet(7, 3, 2), IncentiveNet(7, 3, 2)
    with pytest.raises(ValueError, match="lookahead_lr"):
        LIOLoss(pol, inc, lookahead_lr=-1.0)
    with pytest.raises(ValueError, match="gamma"):
        LIOLoss(pol, inc, lookahead_lr=1.0, gamma=1.5)
    with pytest.raises(ValueError, match="agents"):
        LIOLoss(pol, IncentiveNet(11, 3, 3), lookahead_lr=1.0)
    with pytest.raises(TypeError, match="PolicyNet"):
        LIOLoss(torch.nn.Linear(2, 2), inc, lookahead_lr=1.0)


@pytest.mark.parametrize(
    "transforms",
    ["none", "reverse_known", "partial_known", "sanity_bound", "fake_incentive"],
)
@pytest.mark.parametrize("n,m", [(2, 1), (3, 2)])
def test_first_order_and_create_graph_give_the_same_gradients(n, m, transforms):
    """The kernel-based first-order path must reproduce the double-backward gradient exactly."""
    from pimbot_rl.transforms import FakeIncentive, IncentiveSanityBound, PartialCommunication, ReversePolicy

    act, learn, knows = [], [], False
    if transforms == "reverse_known":
        learn, knows = [ReversePolicy(0)], True
    elif transforms == "partial_known":
        learn, knows = [PartialCommunication(1)], True
    elif transforms == "sanity_bound":
        learn = [IncentiveSanityBound(0.0, 0.5)]
    elif transforms == "fake_incentive":
        act = [FakeIncentive(0, value=3.0)]
    grads, values = {}, {}
    for mode in ("create_graph", "first_order"):
        _, inc, loss, td = _make(
            n,
            m,
            beta=0.5,
            cost=1.0,
            lookahead_mode=mode,
            act_transforms=act,
            learn_transforms=learn,
            lookahead_models_adversary=knows,
        )
        out = loss(td)
        values[mode] = float(out["loss_incentive"].detach())
        grads[mode] = torch.autograd.grad(out["loss_incentive"], inc.parameter_list())
    assert values["create_graph"] == pytest.approx(values["first_order"], rel=1e-12)
    for a, b in zip(grads["create_graph"], grads["first_order"]):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
