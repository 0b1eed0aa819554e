"""The reference learner's coupled incentive update (``incentive_update="coupled"``).

The central guard: every one of the N sequential Adam steps uses the gradient of the *true*
coupled objective of its giver — loss_i as a function of every η and of the recipients' θ,
with θ̂ = θ + β∇θ J(θ, η) redone honestly — at the parameters the previous givers' steps left.
Directional central differences of that objective, written out independently below, must
match to rel 1e-6 in float64.
"""

from __future__ import annotations

import pandas as pd
import pytest
import torch
from _objectives_common import random_rollout
from tensordict import TensorDict

from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.objectives import IncentiveUpdater, LIOLoss
from pimbot_rl.objectives import functional as F
from pimbot_rl.trainers import AlgorithmConfig, ConfigError, EnvConfig, TrainConfig

S, E, T = 2, 2, 5


def _random_rollout(env, n_agents: int, seed: int, n_actions: int = 3) -> TensorDict:
    return random_rollout(env, n_agents, n_actions, seed, n_steps=T)


def _make(n: int, m: int, *, cost: float = 0.0, outer_epsilon=0.0, **kw):
    torch.manual_seed(0)
    env = EscapeRoomEnv(n, m, batch_size=(S, E))
    pol = PolicyNet(4 * n - 1, 3, n, hidden=(6, 5), param_shape=(S,), epsilon=0.3).double()
    inc = IncentiveNet(4 * n - 1, 3, n, hidden=(6, 4), param_shape=(S,)).double()
    with torch.no_grad():  # zero biases put dead ReLUs exactly on their kink, where θ̂(θ) jumps
        for prm in [*pol.parameter_list(), *inc.parameter_list()]:
            prm.add_(0.1 * torch.randn_like(prm))
    loss = LIOLoss(
        pol,
        inc,
        lookahead_lr=0.5,
        entropy_coeff=0.01,
        cost_coeff=cost,
        incentive_update="coupled",
        outer_epsilon=outer_epsilon,
        **kw,
    )
    td = TensorDict(pre=_random_rollout(env, n, 1), post=_random_rollout(env, n, 2), batch_size=[S, E, T])
    return pol, inc, loss, td


def _true_coupled_loss(loss: LIOLoss, td: TensorDict, giver: int, eta, theta) -> torch.Tensor:
    """loss_giver(η, θ), written out from the definition (no create_graph anywhere)."""
    pol, inc = loss.policy_net, loss.incentive_net
    obs, action, reward, valid = loss._read(td["pre"])
    incentive = inc.functional(eta, obs, action)  # every giver's real incentives
    learning_reward = reward + incentive.sum(-2)
    theta = [t.detach().requires_grad_(True) for t in theta]
    with torch.enable_grad():
        probs = pol.functional(theta, obs)
        logp, ent = F.log_prob_and_entropy(probs, action)
        ret = F.discounted_returns(learning_reward, loss.gamma, valid)
        j = F.reduce_episodes((logp * ret + loss.entropy_coeff * ent) * valid.unsqueeze(-1), 1, 1)
        grads = torch.autograd.grad(j.sum(), theta)
    theta_hat = [t.detach() + loss.lookahead_lr * g for t, g in zip(theta, grads)]
    obs_h, action_h, reward_h, valid_h = loss._read(td["post"])
    probs_h = pol.functional(theta_hat, obs_h, epsilon=loss.outer_epsilon)
    logp_h, _ = F.log_prob_and_entropy(probs_h, action_h)
    logp_h = logp_h * valid_h.unsqueeze(-1)
    others = logp_h.sum(-1) - logp_h[..., giver]
    ret_h = F.discounted_returns(reward_h, loss.gamma, valid_h)[..., giver]
    return -(others * ret_h).sum() / E


def _true_cost(loss: LIOLoss, td: TensorDict, giver: int, eta) -> torch.Tensor:
    obs, action, _, valid = loss._read(td["pre"])
    given = loss.incentive_net.functional(eta, obs, action)[..., giver, :].abs().sum(-1)
    disc = loss.gamma ** torch.arange(given.shape[-1], dtype=given.dtype)
    return loss.cost_coeff * (given * disc * valid).sum() / E


def _directional(f, params, direction, h=1e-6) -> float:
    plus = f([p + h * d for p, d in zip(params, direction)])
    minus = f([p - h * d for p, d in zip(params, direction)])
    return float((plus - minus) / (2 * h))


@pytest.mark.parametrize("cost", [0.0, 0.3], ids=["no_cost", "cost"])
@pytest.mark.parametrize("n,m", [(3, 2), (4, 2)], ids=["ER32", "ER42"])
def test_every_sequential_step_follows_the_true_coupled_gradient(n, m, cost):
    pol, inc, loss, td = _make(n, m, cost=cost)
    upd = IncentiveUpdater(loss, lr_incentive=0.05, lr_cost=0.05, adam_eps_style="tf")
    eta = inc.parameter_list()
    work = upd.policy_work
    n_eta = len(eta)
    gen = torch.Generator().manual_seed(7)
    calls: list[tuple[str, int]] = []
    real_step = upd._step
    checked = {"inc": 0, "cost": 0}
    at_inc_step: dict[str, list[torch.Tensor]] = {}

    def checking_step(opt, grads):
        kind = "inc" if any(opt is o for o in upd.opt_incentive) else "cost"
        giver = (upd.opt_incentive if kind == "inc" else upd.opt_cost).index(opt)
        calls.append((kind, giver))
        if kind == "inc":
            at_inc_step["eta"] = [p.detach().clone() for p in eta]
        # both gradients of a giver are taken at the η its incentive step started from
        eta_now = at_inc_step["eta"]
        work_now = [w.detach().clone() for w in work]
        for _ in range(3):
            if kind == "inc":
                direction = [
                    torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in [*eta_now, *work_now]
                ]

                def f(ps):
                    return _true_coupled_loss(loss, td, giver, ps[:n_eta], ps[n_eta:])

                fd = _directional(f, [*eta_now, *work_now], direction)
            else:
                direction = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in eta_now]
                fd = _directional(lambda ps: _true_cost(loss, td, giver, ps), eta_now, direction)
            analytic = float(sum((g * d).sum() for g, d in zip(grads, direction)))
            assert analytic == pytest.approx(fd, rel=1e-6, abs=1e-10), (kind, giver)
            checked[kind] += abs(fd) > 1e-6
        real_step(opt, grads)

    upd._step = checking_step
    theta0 = [p.detach().clone() for p in pol.parameter_list()]
    la = loss.lookahead(td["pre"], differentiable=False)
    upd.step(td["pre"], td["post"], la)
    expected = [("inc", i) for i in range(n)]
    if cost:
        expected = [c for i in range(n) for c in (("inc", i), ("cost", i))]
    assert calls == expected  # agent order, each giver's cost step right after its incentive step
    assert checked["inc"] >= 3 * n - 1 and (not cost or checked["cost"] >= 3 * n - 1)
    # the real θ is untouched (θ ← θ̂ is the trainer's step 5); the working copy moved
    assert all(torch.equal(a, b) for a, b in zip(theta0, pol.parameter_list()))
    assert any(not torch.equal(a, b) for a, b in zip(theta0, work))


def test_coupled_moves_every_giver_while_own_moves_only_its_own():
    """loss_i alone (giver 0's Adam) moves η_k of other givers under coupled, never under own."""
    _, inc, loss, td = _make(3, 2)
    upd = IncentiveUpdater(loss, lr_incentive=0.05, lr_cost=0.0)
    eta0 = [p.detach().clone() for p in inc.parameter_list()]
    loss_0, _ = loss.giver_losses(td, 0, upd.policy_work)
    grads = torch.autograd.grad(loss_0, inc.parameter_list())
    assert any(float(g[:, 1:].abs().max()) > 1e-8 for g in grads)  # other givers' η get gradient
    assert all(torch.equal(a, b) for a, b in zip(eta0, inc.parameter_list()))
    own = LIOLoss(loss.policy_net, inc, lookahead_lr=0.5, entropy_coeff=0.01, cost_coeff=0.0)
    g_own = torch.autograd.grad(own(td)["loss_incentive"], inc.parameter_list())
    g_sum = torch.autograd.grad(sum(loss.giver_losses(td, i)[0] for i in range(3)), inc.parameter_list())
    assert any(not torch.allclose(a, b) for a, b in zip(g_own, g_sum))


def test_coupled_options_are_validated():
    pol, inc = PolicyNet(7, 3, 2), IncentiveNet(7, 3, 2)
    with pytest.raises(ValueError, match="create_graph"):
        LIOLoss(
            PolicyNet(11, 3, 3),
            IncentiveNet(11, 3, 3),
            lookahead_lr=1e-3,
            incentive_update="coupled",
            lookahead_mode="first_order",
        )
    with pytest.raises(ValueError, match="incentive_update"):
        LIOLoss(pol, inc, lookahead_lr=1e-3, incentive_update="shared")
    with pytest.raises(ValueError, match="outer_epsilon"):
        LIOLoss(pol, inc, lookahead_lr=1e-3, outer_epsilon=1.5)
    with pytest.raises(ValueError, match="cost_units"):
        LIOLoss(pol, inc, lookahead_lr=1e-3, cost_units="reward")
    with pytest.raises(ValueError, match="adam_eps_style"):
        IncentiveUpdater(
            LIOLoss(pol, inc, lookahead_lr=1e-3), lr_incentive=1e-3, lr_cost=0, adam_eps_style="jax"
        )
    with pytest.raises(ValueError, match="giver"):
        _, _, loss, td = _make(3, 2)
        loss.giver_losses(td, 3)
    er32 = EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2)
    with pytest.raises(ConfigError, match="lookahead_mode=create_graph"):
        TrainConfig(env=er32, algorithm=AlgorithmConfig(incentive_update="coupled")).validate()
    # auto picks the mode the rule needs; with two agents coupled is the own rule (first order)
    auto = AlgorithmConfig(incentive_update="coupled", lookahead_mode="auto")
    assert TrainConfig(env=er32, algorithm=auto).validate().resolved_lookahead_mode == "create_graph"
    assert TrainConfig(algorithm=auto).validate().resolved_lookahead_mode == "first_order"
    two = LIOLoss(pol, inc, lookahead_lr=1e-3, incentive_update="coupled", lookahead_mode="first_order")
    assert IncentiveUpdater(two, lr_incentive=1e-3, lr_cost=1e-4).rule == "own"


def test_tf_style_adam_is_torch_adam_with_a_bias_corrected_epsilon():
    """TF1: θ -= lr·√(1-β₂ᵗ)/(1-β₁ᵗ)·m/(√v + ε), written out, against the updater's step."""
    _, inc, loss, td = _make(3, 2, cost=0.0)
    own = LIOLoss(loss.policy_net, inc, lookahead_lr=0.5, entropy_coeff=0.01, cost_coeff=0.0)
    upd = IncentiveUpdater(own, lr_incentive=0.01, lr_cost=0.0, adam_eps_style="tf", eps=1e-3)
    eta = inc.parameter_list()
    m = [torch.zeros_like(p) for p in eta]
    v = [torch.zeros_like(p) for p in eta]
    expected = [p.detach().clone() for p in eta]
    for t in range(1, 4):
        grads = torch.autograd.grad(own(td)["loss_incentive"], eta)
        for k, g in enumerate(grads):
            m[k] = 0.9 * m[k] + 0.1 * g
            v[k] = 0.999 * v[k] + 0.001 * g * g
            lr_t = 0.01 * (1 - 0.999**t) ** 0.5 / (1 - 0.9**t)
            expected[k] = expected[k] - lr_t * m[k] / (v[k].sqrt() + 1e-3)
        la = own.lookahead(td["pre"])
        upd.step(td["pre"], td["post"], la)
        for p, e in zip(eta, expected):
            assert torch.allclose(p, e, rtol=1e-9, atol=1e-12), t


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): 200 episodes, evaluated every 50, checkpointed at the end."""
    return dict(episodes=200, eval_every=50, n_eval=4, checkpoint_every=200)


@pytest.mark.parametrize("ipd", [False, True], ids=["ER21", "IPD"])
def test_own_and_coupled_are_the_same_update_with_two_agents(ipd):
    """With N = 2, giver i's loss depends on η_i alone: both rules take the same steps (float64)."""
    steps = {}
    for mode in ("own", "coupled"):
        torch.manual_seed(0)
        if ipd:
            from pimbot_rl.envs import IteratedPrisonersDilemmaEnv

            env, obs_dim, n_actions = IteratedPrisonersDilemmaEnv(batch_size=(S, E)), 5, 2
        else:
            env, obs_dim, n_actions = EscapeRoomEnv(2, 1, batch_size=(S, E)), 7, 3
        pol = PolicyNet(obs_dim, n_actions, 2, hidden=(6, 5), param_shape=(S,), epsilon=0.3).double()
        inc = IncentiveNet(obs_dim, n_actions, 2, hidden=(6, 4), param_shape=(S,)).double()
        kw = dict(lookahead_mode="create_graph", outer_epsilon=0.0, cost_units="sigmoid", cost_coeff=0.5)
        loss = LIOLoss(pol, inc, lookahead_lr=0.5, incentive_update=mode, **kw)
        upd = IncentiveUpdater(
            loss, lr_incentive=0.01, lr_cost=0.01, adam_eps_style="tf", shortcut_two_agents=False
        )
        assert upd.rule == mode
        for it in range(4):  # several iterations: the Adam moments must agree too
            tau, tau_hat = (
                _random_rollout(env, 2, 10 + it, n_actions),
                _random_rollout(env, 2, 20 + it, n_actions),
            )
            la = loss.lookahead(tau, differentiable=upd.needs_differentiable_lookahead)
            upd.step(tau, tau_hat, la)
            loss.apply_update(la)
        steps[mode] = [p.detach().clone() for p in [*inc.parameter_list(), *pol.parameter_list()]]
    for a, b in zip(steps["own"], steps["coupled"]):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-13)


def test_coupled_seed_runs_the_same_alone_or_in_a_batch(train_run):
    env = EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2)
    algo = AlgorithmConfig(incentive_update="coupled", lookahead_mode="create_graph")
    together = train_run("together", env=env, algorithm=algo, seeds=[3, 4, 5], n_seeds=3)
    alone = train_run("alone", env=env, algorithm=algo, seeds=[4], n_seeds=1)
    row = together[together.seed == 4].reset_index(drop=True)
    pd.testing.assert_frame_equal(row, alone, check_exact=False, rtol=1e-5, atol=1e-6)


def test_coupled_run_resumes_bit_identically(train_run):
    env = EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2)
    algo = AlgorithmConfig(incentive_update="coupled", lookahead_mode="create_graph", adam_eps_style="tf")
    full = train_run("full", env=env, algorithm=algo, checkpoint_every=100)
    train_run("half", env=env, algorithm=algo, episodes=100, checkpoint_every=100)
    resumed = train_run("half", env=env, algorithm=algo, checkpoint_every=100, resume=True)
    pd.testing.assert_frame_equal(full, resumed)


def test_plain_softmax_outer_loss_stays_finite_for_a_peaked_policy():
    """outer_epsilon=0 uses log_softmax: a probability that underflows in float32 (a policy made
    very peaked, as a fake incentive of 50 per step does) must not turn loss_i into -inf/NaN."""
    pol, inc = PolicyNet(7, 3, 2, hidden=(6, 5), epsilon=0.3), IncentiveNet(7, 3, 2, hidden=(6, 4))
    with torch.no_grad():
        pol.mlp.weight2.mul_(1e4)  # logits of order 1e4: softmax probabilities underflow to 0
    env = EscapeRoomEnv(2, 1, batch_size=(4,))

    def f32(td):
        return td.apply(lambda x: x.float() if x.is_floating_point() else x)

    td = TensorDict(
        pre=f32(random_rollout(env, 2, 3, 1)), post=f32(random_rollout(env, 2, 3, 2)), batch_size=[4, 5]
    )
    assert bool((torch.softmax(pol.mlp(td["post", "agents", "observation"]), -1) == 0).any())
    for mode in ("create_graph", "first_order"):
        loss = LIOLoss(pol, inc, lookahead_lr=1e-4, outer_epsilon=0.0, lookahead_mode=mode)
        out = loss(td)
        grads = torch.autograd.grad(out["loss_incentive"], inc.parameter_list())
        assert bool(torch.isfinite(out["loss_incentive"])), mode
        assert all(bool(torch.isfinite(g).all()) for g in grads), mode
