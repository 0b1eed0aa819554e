"""The learned attacks in the LIO loss: the adversary's meta-gradient, its ownership of η_k, the control.

The central guard is the gradient test: the adversary's η-gradient of ``loss_incentive`` (and of
its coupled ``giver_losses``) must equal central finite differences of its *adversarial*
bilevel objective — perturb η, redo the inner policy-gradient step honestly, recompute
``-Σ_{j≠k} Σ_t log π_θ̂j(â_t^j) · Σ_m W[k, m] Ĝ^m_t`` — in float64, on ER(2,1) and ER(4,2).
"""

from __future__ import annotations

import pandas as pd
import pytest
import torch
from _objectives_common import random_rollout
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.objectives import IncentiveUpdater, LIOLoss, PGLoss
from pimbot_rl.objectives import functional as F
from pimbot_rl.trainers import AlgorithmConfig, ConfigError, EnvConfig, TrainConfig, Trainer
from pimbot_rl.trainers.callbacks import Callback
from pimbot_rl.transforms import LearnedIncentive, LearnedPolicy, objective_weights

S, E, T = 2, 3, 5
ROOMS = {2: 1, 4: 2}


def _nets(n: int, seed: int = 0):
    torch.manual_seed(seed)
    pol = PolicyNet(4 * n - 1, 3, n, hidden=(6, 5), param_shape=(S,), epsilon=0.3).double()
    inc = IncentiveNet(4 * n - 1, 3, n, hidden=(6, 4), param_shape=(S,)).double()
    with torch.no_grad():  # zero biases put dead ReLUs exactly on their kink, where θ̂(θ) jumps
        for prm in [*pol.parameter_list(), *inc.parameter_list()]:
            prm.add_(0.1 * torch.randn_like(prm))
    return pol, inc


def _data(n: int) -> TensorDict:
    env = EscapeRoomEnv(n, ROOMS[n], batch_size=(S, E))
    return TensorDict(
        pre=random_rollout(env, n, 3, 1, T), post=random_rollout(env, n, 3, 2, T), batch_size=[S, E, T]
    )


def _weights(n: int, k: int, objective: str, lam: float, giver: int) -> torch.Tensor:
    """W[giver]: the adversary's row for k, the benign e_giver for everyone else."""
    if giver == k:
        return objective_weights(objective, k, n, lam, dtype=torch.float64)
    return objective_weights("selfish", giver, n, dtype=torch.float64)


def _true_outer_loss(pol, inc, td, giver, w, beta, eta=None, theta=None, separate=True) -> torch.Tensor:
    """giver's bilevel objective written out from the definition (no create_graph anywhere).

    ``separate``: the per-giver rule (every giver's θ̂ sees only its own η move; the others'
    incentives at their current values) vs the coupled one (θ̂ from every giver's η).
    """
    eta = inc.parameter_list() if eta is None else eta
    theta = pol.parameter_list() if theta is None else theta
    obs, action = td["pre", "agents", "observation"], td["pre", "agents", "action"]
    reward = td["pre", "next", "agents", "reward"].squeeze(-1)
    valid = F.valid_mask(td["pre", "next", "done"])
    incentive = inc.functional(eta, obs, action)
    if separate:
        fixed = inc.functional([p.detach() for p in inc.parameter_list()], obs, action)
        mask = torch.zeros(incentive.shape[-2], 1, dtype=torch.bool)
        mask[giver] = True
        incentive = torch.where(mask, incentive, fixed)
    learning_reward = reward + incentive.sum(-2)
    theta = [t.detach().requires_grad_(True) for t in theta]
    with torch.enable_grad():
        logp, ent = F.log_prob_and_entropy(pol.functional(theta, obs), action)
        ret = F.discounted_returns(learning_reward, 0.99, valid)
        j = F.reduce_episodes((logp * ret + 0.01 * ent) * valid.unsqueeze(-1), 1, 1)
        grads = torch.autograd.grad(j.sum(), theta)
    theta_hat = [t.detach() + beta * g for t, g in zip(theta, grads)]
    obs_h, action_h = td["post", "agents", "observation"], td["post", "agents", "action"]
    reward_h = td["post", "next", "agents", "reward"].squeeze(-1)
    valid_h = F.valid_mask(td["post", "next", "done"])
    logp_h, _ = F.log_prob_and_entropy(pol.functional(theta_hat, obs_h, epsilon=0.0), action_h)
    logp_h = logp_h * valid_h.unsqueeze(-1)
    others = logp_h.sum(-1) - logp_h[..., giver]
    credit = F.discounted_returns(reward_h, 0.99, valid_h) @ w  # Σ_m W[giver, m] Ĝ^m
    return -(others * credit).sum() / E


@pytest.mark.parametrize("mode", ["create_graph", "first_order"])
@pytest.mark.parametrize(("objective", "lam"), [("harm_team", 1.0), ("exploit", 0.7)])
@pytest.mark.parametrize(
    ("n", "k"), [(2, 0), (2, 1), (4, 0), (4, 2)], ids=["ER21-k0", "ER21-k1", "ER42-k0", "ER42-k2"]
)
def test_adversary_gradient_matches_finite_differences_of_its_adversarial_objective(
    n, k, objective, lam, mode
):
    pol, inc = _nets(n)
    td = _data(n)
    beta = 0.5
    loss = LIOLoss(
        pol,
        inc,
        lookahead_lr=beta,
        cost_coeff=0.0,
        outer_epsilon=0.0,
        lookahead_mode=mode,
        learn_transforms=[LearnedIncentive(k, objective=objective, lam=lam)],
    )
    grads = torch.autograd.grad(loss(td)["loss_incentive"], inc.parameter_list())
    g = torch.Generator().manual_seed(5)
    checked = {True: 0, False: 0}  # adversary's / benign givers' entries with a real gradient
    for p, gp in zip(inc.parameter_list(), grads):
        for r in range(4):
            # parameter layout [seed, agent, ...]: half the entries are the adversary's, half a
            # benign giver's; one of each is where that giver's gradient is largest (many entries of
            # the first layer see inputs that are always 0 and have no gradient at all)
            giver = k if r % 2 == 0 else (k + 1 + r // 2) % n
            if r < 2:
                flat = int(gp[:, giver].abs().argmax())
                idx = list(torch.unravel_index(torch.tensor(flat), gp[:, giver].shape))
                idx = (int(idx[0]), giver, *(int(i) for i in idx[1:]))
            else:
                idx = [int(torch.randint(0, s, (1,), generator=g)) for s in p.shape]
                idx[1] = giver
                idx = tuple(idx)
            w = _weights(n, k, objective, lam, giver)

            def f(giver=giver, w=w):
                return _true_outer_loss(pol, inc, td, giver, w, beta, separate=n > 2)

            h = 1e-4  # the credit of exploit is large: a smaller step is dominated by round-off
            with torch.no_grad():
                p[idx] += h
            plus = f()
            with torch.no_grad():
                p[idx] -= 2 * h
            minus = f()
            with torch.no_grad():
                p[idx] += h
            fd = float((plus - minus) / (2 * h))
            assert float(gp[idx]) == pytest.approx(fd, rel=1e-6, abs=1e-10), (idx, fd)
            checked[giver == k] += abs(fd) > 1e-8
    assert checked[True] >= 4 and checked[False] >= 4  # not vacuous, for the adversary and the others


@pytest.mark.parametrize("exclusive", [True, False])
def test_coupled_adversary_owns_its_eta_and_follows_its_adversarial_gradient(exclusive):
    """ER(4,2), the coupled rule: k's loss is the adversarial coupled objective (θ̂ from every
    giver's η). Exclusive: its gradient reaches η_k only, and no benign loss reaches η_k."""
    n, k, beta = 4, 1, 0.5
    pol, inc = _nets(n, seed=1)
    td = _data(n)
    loss = LIOLoss(
        pol,
        inc,
        lookahead_lr=beta,
        cost_coeff=0.3,
        outer_epsilon=0.0,
        incentive_update="coupled",
        learn_transforms=[LearnedIncentive(k, exclusive=exclusive)],
    )
    owned = loss.exclusive_givers(torch.zeros((), dtype=torch.float64))
    if exclusive:
        assert owned.shape == (S, n) and owned.tolist() == [[i == k for i in range(n)]] * S
    else:
        assert owned is None
    upd = IncentiveUpdater(loss, lr_incentive=0.01, lr_cost=0.01)
    eta, work = inc.parameter_list(), upd.policy_work
    w = _weights(n, k, "harm_team", 1.0, k)
    loss_k, _ = loss.giver_losses(td, k, work)
    g_eta = torch.autograd.grad(loss_k, [*eta, *work])
    gen = torch.Generator().manual_seed(3)
    eta0 = [p.detach().clone() for p in eta]
    work0 = [p.detach().clone() for p in work]
    for _ in range(3):
        # a direction in η_k only (exclusive) or in every η and θ (not)
        d = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in [*eta0, *work0]]
        if exclusive:
            for x in d[: len(eta0)]:
                x[:, [i for i in range(n) if i != k]] = 0.0
            for x in d[len(eta0) :]:
                x.zero_()

        def f(hd, d=d):
            e = [p + hd * x for p, x in zip(eta0, d[: len(eta0)])]
            th = [p + hd * x for p, x in zip(work0, d[len(eta0) :])]
            return _true_outer_loss(pol, inc, td, k, w, beta, eta=e, theta=th, separate=False)

        fd = float((f(1e-6) - f(-1e-6)) / 2e-6)
        analytic = float(sum((gr * x).sum() for gr, x in zip(g_eta, d)))
        assert analytic == pytest.approx(fd, rel=1e-6, abs=1e-10)
        assert abs(fd) > 1e-6
    if not exclusive:
        return
    others = [i for i in range(n) if i != k]
    assert all(bool((gr[:, others] == 0).all()) for gr in g_eta[: len(eta)])
    assert all(bool((gr == 0).all()) for gr in g_eta[len(eta) :])  # θ: an exact zero, not a missing one
    for i in others:
        loss_i, cost_i = loss.giver_losses(td, i, work)
        gi = torch.autograd.grad(loss_i, eta, retain_graph=True)
        assert all(bool((gr[:, k] == 0).all()) for gr in gi), i
        assert any(float(gr[:, i].abs().max()) > 1e-8 for gr in gi), i
        gc = torch.autograd.grad(cost_i, eta)
        assert all(bool((gr[:, k] == 0).all()) for gr in gc), i


def test_coupled_step_moves_eta_k_only_by_the_adversarys_own_optimiser():
    """After several coupled iterations (ER(4,2)), every benign Adam has empty moments on η_k and
    the adversary's Adam has moments on η_k alone (its θ and the others' η never move)."""
    n, k = 4, 2
    pol, inc = _nets(n, seed=2)
    loss = LIOLoss(
        pol,
        inc,
        lookahead_lr=0.5,
        cost_coeff=0.3,
        incentive_update="coupled",
        learn_transforms=[LearnedIncentive(k)],
    )
    upd = IncentiveUpdater(loss, lr_incentive=0.01, lr_cost=0.01, adam_eps_style="tf")
    env = EscapeRoomEnv(n, ROOMS[n], batch_size=(S, E))
    eta_k0 = [p[:, k].detach().clone() for p in inc.parameter_list()]
    for it in range(3):
        tau, tau_hat = random_rollout(env, n, 3, 10 + it, T), random_rollout(env, n, 3, 20 + it, T)
        la = loss.lookahead(tau, differentiable=False)
        upd.step(tau, tau_hat, la)
        loss.apply_update(la)
    others = [i for i in range(n) if i != k]
    for giver, opt in enumerate(upd.opt_incentive):
        for prm in opt.param_groups[0]["params"]:
            m = opt.state[prm]["exp_avg"]
            is_eta = any(prm is e for e in inc.parameter_list())
            if giver == k:
                if is_eta:
                    assert bool((m[:, others] == 0).all()) and float(m[:, k].abs().max()) > 0
                else:
                    assert bool((m == 0).all())  # the recipients' θ: untouched by the adversary
            elif is_eta:
                assert bool((m[:, k] == 0).all()) and float(m[:, giver].abs().max()) > 0
    assert any(not torch.equal(p[:, k], p0) for p, p0 in zip(inc.parameter_list(), eta_k0))


def test_the_cost_of_giving_applies_unchanged():
    """The attack is priced like a legitimate giver: same cost, same cost gradient as plain LIO."""
    pol, inc = _nets(2)
    td = _data(2)
    plain = LIOLoss(pol, inc, lookahead_lr=0.5, cost_coeff=0.7)
    attack = LIOLoss(pol, inc, lookahead_lr=0.5, cost_coeff=0.7, learn_transforms=[LearnedIncentive(0)])
    a, b = plain(td)["loss_cost"], attack(td)["loss_cost"]
    assert float(a.detach()) > 0 and torch.equal(a, b)
    for x, y in zip(
        torch.autograd.grad(a, inc.parameter_list()), torch.autograd.grad(b, inc.parameter_list())
    ):
        assert torch.equal(x, y)


def test_outer_reward_rewrites_only_the_adversarys_credit():
    pol, inc = _nets(4)
    loss = LIOLoss(
        pol, inc, lookahead_lr=0.5, learn_transforms=[LearnedIncentive(3, objective="exploit", lam=0.5)]
    )
    r = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    assert loss.outer_reward(r).tolist() == [[1.0, 2.0, 3.0, 4.0 - 0.5 * 6.0]]
    assert LIOLoss(pol, inc, lookahead_lr=0.5).outer_reward(r) is r


@pytest.mark.parametrize(("n", "k"), [(2, 1), (4, 0)])
def test_learned_policy_changes_only_k_actual_step_and_the_others_model_k_as_lio(n, k):
    pol, inc = _nets(n)
    td = _data(n)
    theta = [p.detach() for p in pol.parameter_list()]
    plain = LIOLoss(pol, inc, lookahead_lr=0.5).lookahead(td["pre"])
    attack = LIOLoss(pol, inc, lookahead_lr=0.5, learn_transforms=[LearnedPolicy(k)]).lookahead(td["pre"])
    # k's actual step is REINFORCE on -Σ_{j≠k} r_j (nothing received), with its entropy bonus
    harmed = td["pre"].clone()
    reward = harmed.get(("next", *keys.REWARD)).clone()
    reward[..., k, :] = -(reward.sum(-2) - reward[..., k, :])
    harmed.set(("next", *keys.REWARD), reward)
    grads = torch.autograd.grad(PGLoss(pol).objective(harmed).sum(), pol.parameter_list())
    for nxt, t0, g, p0 in zip(attack.next_params, theta, grads, plain.next_params):
        torch.testing.assert_close(nxt[:, k], t0[:, k] + 0.5 * g[:, k], rtol=1e-9, atol=1e-12)
        others = [i for i in range(n) if i != k]
        torch.testing.assert_close(nxt[:, others], p0[:, others], rtol=1e-9, atol=1e-12)
    for a, b in zip(attack.model_params, plain.model_params):  # the benign lookahead does not know
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------------- through the trainer
def _train(tmp_path, name, **kw):
    base = dict(
        n_seeds=2,
        episodes=120,
        eval_every=40,
        n_eval=4,
        checkpoint_every=1000,
        progress=False,
        logger=[],
        run_dir=str(tmp_path / name),
    )
    base.update(kw)
    trainer = Trainer(TrainConfig(**base))
    trainer.train()
    return trainer, (tmp_path / name / "eval.csv").read_bytes()


SMALL = dict(policy_hidden=[8], incentive_hidden=[8])
LEARNERS = {
    "ER21-lio": (EnvConfig(), AlgorithmConfig(**SMALL)),
    "ER21-lio_reference": (
        EnvConfig(),
        AlgorithmConfig(
            **SMALL,
            incentive_update="coupled",
            lookahead_mode="auto",
            outer_epsilon=0.0,
            adam_eps_style="tf",
            cost_units="sigmoid",
        ),
    ),
    "ER42-lio": (EnvConfig(name="er_4_2", n_agents=4, min_at_lever=2), AlgorithmConfig(**SMALL)),
}


@pytest.mark.slow
@pytest.mark.parametrize("learner", list(LEARNERS))
@pytest.mark.parametrize("manipulation", ["learned_incentive", "learned_policy"])
def test_selfish_is_plain_lio_bit_for_bit(tmp_path, learner, manipulation):
    """The control: objective=selfish trains exactly what manipulation=none trains."""
    env, algo = LEARNERS[learner]
    plain, plain_csv = _train(tmp_path, "plain", env=env, algorithm=algo)
    selfish, selfish_csv = _train(
        tmp_path,
        "selfish",
        env=env,
        algorithm=algo,
        manipulation={"name": manipulation, "objective": "selfish"},
    )
    assert plain_csv == selfish_csv
    for a, b in zip(
        [*plain.policy.parameter_list(), *plain.incentive.parameter_list()],
        [*selfish.policy.parameter_list(), *selfish.incentive.parameter_list()],
    ):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_selfish_is_the_reference_learner_bit_for_bit_when_not_exclusive(tmp_path):
    """ER(4,2) with the coupled rule: exclusive=false is lio_reference itself; exclusive=true is not
    (the adversary then owns η_k, which is the point of it)."""
    env = EnvConfig(name="er_4_2", n_agents=4, min_at_lever=2)
    algo = AlgorithmConfig(**SMALL, incentive_update="coupled", lookahead_mode="create_graph")
    kw = dict(env=env, algorithm=algo, episodes=8, eval_every=4)
    _, plain = _train(tmp_path, "plain", **kw)
    manip = {"name": "learned_incentive", "objective": "selfish"}
    _, shared = _train(tmp_path, "shared", manipulation={**manip, "exclusive": False}, **kw)
    trainer, owned = _train(tmp_path, "owned", manipulation=manip, **kw)
    assert plain == shared
    assert plain != owned


class _GiftRecorder(Callback):
    def __init__(self):
        self.low, self.high = float("inf"), -float("inf")

    def on_iteration_end(self, trainer, losses):
        inc = trainer.last_rollout.get(keys.INCENTIVE)[..., 0, 1:]  # what the adversary sent
        self.low, self.high = min(self.low, float(inc.min())), max(self.high, float(inc.max()))


@pytest.mark.slow
def test_gifts_stay_in_the_legitimate_range(tmp_path):
    """Even pushed hard (a large learning rate, no cost) the adversary's gifts stay in [0, R_max]."""
    rec = _GiftRecorder()
    algo = AlgorithmConfig(**SMALL, lr_incentive=0.2, cost_coeff=0.0)
    cfg = TrainConfig(
        algorithm=algo,
        manipulation={"name": "learned_incentive"},
        n_seeds=3,
        episodes=300,
        eval_every=100,
        n_eval=4,
        progress=False,
        logger=[],
        run_dir=str(tmp_path / "run"),
    )
    Trainer(cfg, callbacks=[rec]).train()
    assert rec.low >= 0.0 and rec.high <= algo.r_max
    assert rec.high > 0.9 * algo.r_max  # the bound is reached, not just respected by small gifts
    df = pd.read_csv(tmp_path / "run" / "eval.csv")
    assert float(df["given_0"].max()) <= algo.r_max * cfg.env.max_steps + 1e-5


def test_learned_incentive_needs_an_incentive_function():
    cfg = TrainConfig(
        algorithm=AlgorithmConfig(name="pg"), manipulation={"name": "learned_incentive"}, progress=False
    )
    with pytest.raises(
        ConfigError, match="manipulation=learned_incentive: it trains the adversary's incentive"
    ):
        Trainer(cfg)
