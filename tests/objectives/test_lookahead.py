"""The lookahead module, the losses on a policy that is not a PolicyNet, and the mode defaults."""

from __future__ import annotations

import inspect

import pytest
import torch
from _objectives_common import random_rollout
from tensordict import TensorDict

from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.objectives import LOOKAHEAD_MODES, LIOLoss, PGLoss
from pimbot_rl.objectives.lookahead import giver_copies, policy_step
from pimbot_rl.trainers import AlgorithmConfig, TrainConfig, Trainer
from pimbot_rl.trainers import config as train_config

S, E, T = 2, 3, 5


class LinearPolicy(torch.nn.Module):
    """A linear softmax policy ``π = (1-ε)·softmax(o·W) + ε/|A|`` with one ``W`` ``[S, N, D, A]``
    per seed and agent: a :class:`FunctionalPolicy` written from scratch, not a PolicyNet."""

    def __init__(self, obs_dim: int, n_actions: int, n_agents: int, epsilon: float) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(
            0.3 * torch.randn(S, n_agents, obs_dim, n_actions, dtype=torch.float64)
        )
        self.n_agents, self.n_actions, self.epsilon = n_agents, n_actions, epsilon

    @property
    def param_shape(self) -> tuple[int, ...]:
        return (S,)

    def parameter_list(self) -> list[torch.Tensor]:
        return [self.weight]

    def _logits(self, params, obs, n_param_dims):
        w = params[0]
        q = 1 if n_param_dims is None else n_param_dims
        w = w.view(*w.shape[:q], *([1] * (obs.dim() - 2 - q)), *w.shape[q:])  # [*Q, 1.., N, D, A]
        return torch.matmul(obs.unsqueeze(-2), w).squeeze(-2)

    def functional(self, params, obs, epsilon=None, n_param_dims=None):
        eps = self.epsilon if epsilon is None else epsilon
        return (1.0 - eps) * torch.softmax(self._logits(params, obs, n_param_dims), -1) + eps / self.n_actions

    def functional_log_probs(self, params, obs, epsilon=None, n_param_dims=None):
        return torch.log(self.functional(params, obs, epsilon, n_param_dims))


class LinearFirstOrderPolicy(LinearPolicy):
    """:class:`LinearPolicy` with the per-sample gradient factors: a :class:`FirstOrderPolicy`."""

    @torch.no_grad()
    def log_prob_grad_features(self, params, obs, action, epsilon=None):
        # one layer: ∇W log π(a) = o ⊗ δ, δ = (1-ε)·s_a·(onehot(a) - s)/p_a; blocks [S·N, E·T, ...]
        eps = self.epsilon if epsilon is None else epsilon
        soft = torch.softmax(self._logits(params, obs, 1), -1)
        s_a = torch.gather(soft, -1, action.unsqueeze(-1))
        onehot = torch.nn.functional.one_hot(action, self.n_actions).to(soft.dtype)
        delta = (onehot - soft) * ((1.0 - eps) * s_a / ((1.0 - eps) * s_a + eps / self.n_actions))

        def blocks(x):  # [S, E, T, N, k] -> [S·N, E·T, k]
            return x.movedim(-2, 1).reshape(S * self.n_agents, -1, x.shape[-1])

        return [(blocks(obs), blocks(delta))]


def _data(n: int = 3, m: int = 2):
    torch.manual_seed(0)
    env = EscapeRoomEnv(n, m, batch_size=(S, E))
    tau, tau_hat = random_rollout(env, n, 3, 1, n_steps=T), random_rollout(env, n, 3, 2, n_steps=T)
    return 4 * n - 1, TensorDict(pre=tau, post=tau_hat, batch_size=[S, E, T])


@pytest.mark.parametrize("n,m", [(2, 1), (3, 2)])
def test_lio_on_a_linear_policy_gives_the_same_gradient_in_both_modes(n, m):
    """Both modes only use the FunctionalPolicy / FirstOrderPolicy methods, so they must agree
    for any architecture that implements them (create_graph never calls the factors)."""
    obs_dim, td = _data(n, m)
    pol = LinearFirstOrderPolicy(obs_dim, 3, n, epsilon=0.3)
    inc = IncentiveNet(obs_dim, 3, n, hidden=(8, 5), param_shape=(S,)).double()
    values, grads = {}, {}
    for mode in LOOKAHEAD_MODES:
        loss = LIOLoss(pol, inc, lookahead_lr=0.5, cost_coeff=0.5, lookahead_mode=mode)
        out = loss(td)
        values[mode] = float(out["loss_incentive"].detach())
        grads[mode] = torch.autograd.grad(out["loss_incentive"], inc.parameter_list())
    assert values["create_graph"] == pytest.approx(values["first_order"], rel=1e-12)
    assert sum(float(g.abs().sum()) for g in grads["create_graph"]) > 0
    for a, b in zip(grads["create_graph"], grads["first_order"]):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
    # PGLoss takes it too, and its step is one SGD step on loss_actor
    pg = PGLoss(pol)
    (g,) = torch.autograd.grad(pg(td["pre"])["loss_actor"], pol.parameter_list())
    assert g.shape == pol.weight.shape and bool(g.abs().sum() > 0)


def test_first_order_needs_the_gradient_factors_and_says_so():
    obs_dim, td = _data()
    pol = LinearPolicy(obs_dim, 3, 3, epsilon=0.3)  # no log_prob_grad_features
    inc = IncentiveNet(obs_dim, 3, 3, param_shape=(S,)).double()
    out = LIOLoss(pol, inc, lookahead_lr=0.5, lookahead_mode="create_graph")(td)
    assert torch.autograd.grad(out["loss_incentive"], inc.parameter_list())[0].abs().sum() > 0
    with pytest.raises(
        TypeError, match="LinearPolicy is not a FirstOrderPolicy.*lacks log_prob_grad_features"
    ):
        LIOLoss(pol, inc, lookahead_lr=0.5, lookahead_mode="first_order")
    with pytest.raises(TypeError, match="incentive_network: .*FunctionalIncentive.*lacks r_max"):
        LIOLoss(pol, pol, lookahead_lr=0.5)


def test_lio_objective_is_what_the_lookahead_ascends():
    """LIOLoss.objective (inherited from PGLoss and specialised) includes the incentives received:
    it is the objective the lookahead steps on, not PG's extrinsic-only one."""
    obs_dim, td = _data(2, 1)
    pol = PolicyNet(obs_dim, 3, 2, hidden=(8, 6), param_shape=(S,), epsilon=0.3).double()
    inc = IncentiveNet(obs_dim, 3, 2, hidden=(8, 5), param_shape=(S,)).double()
    loss = LIOLoss(pol, inc, lookahead_lr=0.5)
    j = loss.objective(td["pre"])
    torch.testing.assert_close(j, loss.lookahead(td["pre"]).objective, rtol=0, atol=0)
    assert not torch.allclose(j, PGLoss(pol).objective(td["pre"]))
    assert torch.autograd.grad(j.sum(), inc.parameter_list())[0].abs().sum() > 0


def test_policy_step_is_one_ascent_step_with_or_without_graph():
    theta = torch.tensor([1.0, -2.0], requires_grad=True)
    eta = torch.tensor(3.0, requires_grad=True)
    j = eta * theta.sum() - theta.pow(2).sum() / 2  # ∇θ J = η - θ
    (plain,) = policy_step(j, [theta], 0.5)
    (graph,) = policy_step(j, [theta], 0.5, create_graph=True)
    assert plain.tolist() == graph.tolist() == [2.0, 0.5] and not plain.requires_grad
    assert torch.autograd.grad(graph.sum(), eta)[0].item() == 1.0  # ∂θ̂/∂η = β per entry
    assert j.grad_fn is not None  # the objective's graph survives both calls


def test_giver_copies_keep_only_each_givers_own_row_differentiable():
    eta = torch.rand(3, 3, requires_grad=True)
    inc = eta * (1 - torch.eye(3))
    copies = giver_copies(inc, separate=True)
    assert copies.shape == (3, 3, 3) and torch.equal(copies.detach(), inc.detach().expand(3, 3, 3))
    for i in range(3):
        (g,) = torch.autograd.grad(copies[i].sum(), eta, retain_graph=True)
        assert bool((g[torch.arange(3) != i] == 0).all()) and bool(g[i].abs().sum() > 0)
    assert giver_copies(inc, separate=False).shape == (1, 3, 3)


def test_lookahead_mode_defaults(tmp_path):
    """The loss's own default is create_graph (every option accepts it), the config's is
    first_order (what every saved run used); the trainer always passes the config's mode, so
    the loss default never decides a run. docs/SCIENCE.md §3.6 says the same."""
    assert set(train_config.LOOKAHEAD_MODES) == {*LOOKAHEAD_MODES, "auto"}
    assert inspect.signature(LIOLoss).parameters["lookahead_mode"].default == "create_graph"
    assert AlgorithmConfig().lookahead_mode == "first_order"
    cfg = TrainConfig(n_seeds=1, episodes=2, progress=False, run_dir=str(tmp_path / "run"))
    assert Trainer(cfg).loss.lookahead_mode == cfg.validate().resolved_lookahead_mode == "first_order"
