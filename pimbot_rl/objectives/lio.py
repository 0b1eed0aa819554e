"""LIO — Learning to Incentivize Other learning agents (Yang et al., NeurIPS 2020) as a LossModule.

One LIO iteration (docs/SCIENCE.md §3) with this module::

    tau = rollout(θ, η)                                   # 1. act
    la = loss.lookahead(tau)                              # 2. θ̂ = θ + β ∇θ J(θ, η), graph to η kept
    tau_hat = rollout(loss.acting_policy(la), η)          # 3. act again with θ̂
    out = loss(TensorDict(pre=tau, post=tau_hat), lookahead=la)
    out["loss_incentive"] -> Adam(lr_incentive) on η      # 4. each giver, through θ̂, on its
    out["loss_cost"]      -> Adam(lr_cost) on η           #    extrinsic return in τ̂; L1 cost on τ
    loss.apply_update(la)                                 # 5. θ <- θ̂

The module is deliberately explicit about the second-order path: ``lookahead`` differentiates
each recipient's policy-gradient objective with ``create_graph=True``, so ``loss_incentive``
back-propagates through θ̂ into the incentive parameters η. With ``N > 2`` agents and the
paper's per-giver rule (``incentive_update="own"``), giver ``i``'s loss must only move ``η_i``
through *its own* outer objective; the module then evaluates θ̂ in ``N`` giver-specific copies in
which the incentives of the other givers are constants, so ``∇η_i loss_incentive = ∇η_i loss_i``.
The reference code does otherwise (``incentive_update="coupled"``, docs/SCIENCE.md §3): every
loss_i moves every η and the recipients' θ, one giver after the other, which
:class:`~pimbot_rl.objectives.IncentiveUpdater` performs with :meth:`LIOLoss.giver_losses`.

``lookahead_mode="first_order"`` (the trainer's default for the own rule) reaches the same
gradient without the second-order graph, through per-agent gradient kernels between τ at θ and
τ̂ at θ̂; the tests check both modes against finite differences of the bilevel objective and
against each other.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform
from torchrl.objectives import LossModule

from pimbot_rl import keys
from pimbot_rl.modules.lio import IncentiveNet, PolicyNet, gradient_kernel
from pimbot_rl.objectives import functional as F
from pimbot_rl.transforms.act import ActPipeline


def find_submodule(module: torch.nn.Module, cls: type) -> torch.nn.Module:
    """The first submodule of ``module`` (itself included) that is an instance of ``cls``."""
    for m in module.modules():
        if isinstance(m, cls):
            return m
    raise TypeError(f"expected a module containing a {cls.__name__}, got {type(module).__name__}")


class Lookahead(NamedTuple):
    """The inner step of one LIO iteration (returned by :meth:`LIOLoss.lookahead`)."""

    model_params: list[torch.Tensor]
    """θ̂ as the givers model it, ``[G, *P, N, ...]`` per tensor, with graph to η."""
    next_params: list[torch.Tensor]
    """θ̂ actually reached by every agent (detached), ``[*P, N, ...]`` per tensor."""
    incentive: torch.Tensor
    """``[*B, T, N, N]`` incentives sent on τ, recomputed from η (after act-time replay)."""
    objective: torch.Tensor
    """``[*P, N]`` each agent's actual inner objective J (graph to θ)."""
    n_copies: int
    """Number of giver-specific copies G (1 when N = 2)."""
    inner: tuple | None = None
    """First-order mode: what the outer gradient needs from τ (observations, actions, valid
    steps, per-copy learning rewards with graph to η, objective scale)."""


INCENTIVE_UPDATES = ("own", "coupled")
COST_UNITS = ("incentive", "sigmoid")


def _expand_front(t: torch.Tensor, n: int) -> torch.Tensor:
    return t.unsqueeze(0).expand(n, *t.shape)


class LIOLoss(LossModule):
    """The LIO objectives of every agent: inner policy step, incentive loss and cost of giving.

    Reference: J. Yang, A. Li, M. Farajtabar, P. Sunehag, E. Hughes, H. Zha, "Learning to
    Incentivize Other Learning Agents", NeurIPS 2020.

    Args:
        actor_network: a module containing a :class:`~pimbot_rl.modules.PolicyNet` (e.g. the
            actor of :func:`~pimbot_rl.modules.make_actor`).
        incentive_network: a module containing an :class:`~pimbot_rl.modules.IncentiveNet`.

    Keyword Args:
        lookahead_lr: β, the step size of the inner policy-gradient step (LIO's ``lr_actor``).
        gamma: discount of every return (0.99).
        entropy_coeff: weight of the entropy bonus in the inner objective.
        cost_coeff: weight of the L1 cost of giving (0 disables it, as in IPD).
        act_transforms: act-time manipulations (pimbot_rl transforms); their effect on the
            incentive is replayed on the recomputed incentives so the constants they write
            carry no gradient.
        learn_transforms: learn-time manipulations and defences applied to what the agents
            learn from (incentive matrix, extrinsic reward, objective scale).
        lookahead_models_adversary: if ``False`` (default, as the official PIMbot code), the
            givers' differentiable model of every recipient's update ignores *adversarial*
            learn-time transforms (benign agents do not know who manipulates); defences are
            always modelled. The update each agent actually performs always applies all of them.
        separate_givers: evaluate θ̂ in one copy per giver so that a giver's gradient only comes
            from its own objective (default: whenever N > 2; with N = 2 a recipient's update
            depends on a single giver and one copy is exact).
        lookahead_mode: ``"create_graph"`` (default) differentiates the inner step with
            ``create_graph=True`` and back-propagates ``loss_incentive`` through θ̂ — the
            textbook second-order path. ``"first_order"`` computes the *same* η-gradient
            without a double-backward graph: since θ̂ = θ + β∇θJ and J is linear in the
            rewards, ``∇η loss_i = β ∇η Σ_t (∇θ log π(a_t)·c_i) G_t(η)`` with
            ``c_i = ∇θ̂ loss_i`` (one backward at θ̂) and the directional derivative taken by
            per-agent gradient kernels ``K(t, t̂) = ∇θ log π(a_t)·∇θ̂ log π̂(â_t̂)`` built from
            per-sample activations and errors, never a parameter-sized tensor. Both are
            checked against finite differences of the bilevel objective.
        incentive_update: which parameters each giver's loss moves (docs/SCIENCE.md §3).
            ``"own"`` (default, the paper's description): loss_i moves only η_i (with N > 2
            through giver-specific copies, see ``separate_givers``). ``"coupled"`` (the
            reference code): loss_i is built from every giver's real incentives, so it moves
            every η_k and the recipients' θ; the N updates are sequential, each with its own
            Adam (see :class:`~pimbot_rl.objectives.IncentiveUpdater`, which performs them with
            :meth:`giver_losses`). With N > 2 ``"coupled"`` needs
            ``lookahead_mode="create_graph"`` (its θ-gradient is second order); with N = 2 it is
            the same update as ``"own"`` (tested), which the updater then runs in either mode.
        outer_epsilon: ε of the policy mixture in the outer log-probability log π_θ̂ of
            ``loss_incentive`` (``None``, default: the policy's current ε; ``0.0``: the plain
            softmax, as the reference code).
        cost_units: ``"incentive"`` (default) charges Σ_t γ^t Σ_j |r_ηi^j| on the incentives
            sent; ``"sigmoid"`` charges the sigmoid output before the ×R_max (the reference
            code's cost, ``1/R_max`` of the former).

    Loss entries (all summed over seeds and agents, averaged over the episodes of a seed):
        ``loss_incentive`` (step η with it), ``loss_cost`` (step η with a separate optimiser),
        ``loss_actor`` (``-J``; an SGD step of size β on it gives exactly θ̂). The graph of
        ``loss_incentive`` also reaches θ: differentiate it with respect to η only.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
        >>> env = EscapeRoomEnv(2, 1, batch_size=(4,))
        >>> pol, inc = PolicyNet(7, 3, 2, epsilon=0.5), IncentiveNet(7, 3, 2)
        >>> loss = LIOLoss(pol, inc, lookahead_lr=1e-2)
        >>> tau = env.rollout(5, make_lio_policy(pol, inc), break_when_any_done=False)
        >>> la = loss.lookahead(tau)
        >>> pol_hat = loss.acting_policy(la)  # θ̂, without touching θ
        >>> tau_hat = env.rollout(5, make_lio_policy(pol_hat, inc), break_when_any_done=False)
        >>> out = loss(TensorDict(pre=tau, post=tau_hat, batch_size=[4, 5]), lookahead=la)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_cost', 'loss_incentive']
        >>> g = torch.autograd.grad(out["loss_incentive"], inc.parameter_list())
        >>> all(x.shape == p.shape for x, p in zip(g, inc.parameter_list()))
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`LIOLoss`; change them with :meth:`set_keys`.

        Attributes:
            pre: sub-tensordict holding τ (collected with θ). Defaults to ``"pre"``.
            post: sub-tensordict holding τ̂ (collected with θ̂). Defaults to ``"post"``.
            observation: per-agent observation. Defaults to ``("agents", "observation")``.
            action: executed joint action. Defaults to ``("agents", "action")``.
            reward: extrinsic reward, read under ``"next"``. Defaults to ``("agents", "reward")``.
            done: done flag, read under ``"next"``; only the first episode of each row is used.
                Defaults to ``"done"``.
            valid: optional ``[*B, T]`` mask of valid steps overriding ``done``. Defaults to
                ``"valid"``.
            incentive: the incentive actually sent (read only by manipulations that replay
                recorded values, e.g. random incentives). Defaults to ``("agents", "incentive")``.
        """

        pre: NestedKey = "pre"
        post: NestedKey = "post"
        observation: NestedKey = keys.OBSERVATION
        action: NestedKey = keys.ACTION
        reward: NestedKey = keys.REWARD
        done: NestedKey = keys.DONE
        valid: NestedKey = "valid"
        incentive: NestedKey = keys.INCENTIVE

    default_keys = _AcceptedKeys
    out_keys = ["loss_actor", "loss_incentive", "loss_cost"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictBase
    target_actor_network_params: TensorDictBase
    incentive_network: TensorDictModule
    incentive_network_params: TensorDictBase
    target_incentive_network_params: TensorDictBase

    def __init__(
        self,
        actor_network: torch.nn.Module,
        incentive_network: torch.nn.Module,
        *,
        lookahead_lr: float,
        gamma: float = 0.99,
        entropy_coeff: float = 0.01,
        cost_coeff: float = 1.0,
        act_transforms: Sequence[Transform] = (),
        learn_transforms: Sequence[Transform] = (),
        lookahead_models_adversary: bool = False,
        separate_givers: bool | None = None,
        lookahead_mode: str = "create_graph",
        incentive_update: str = "own",
        outer_epsilon: float | None = None,
        cost_units: str = "incentive",
    ) -> None:
        super().__init__()
        if lookahead_mode not in ("create_graph", "first_order"):
            raise ValueError(
                f"lookahead_mode must be 'create_graph' or 'first_order', got {lookahead_mode!r}"
            )
        if incentive_update not in INCENTIVE_UPDATES:
            raise ValueError(f"incentive_update must be 'own' or 'coupled', got {incentive_update!r}")
        policy_net: PolicyNet = find_submodule(actor_network, PolicyNet)
        n_agents = policy_net.n_agents
        if incentive_update == "coupled":
            if lookahead_mode != "create_graph" and n_agents > 2:
                raise ValueError(
                    "incentive_update='coupled' needs lookahead_mode='create_graph' (loss_i also moves "
                    "the recipients' θ, a second-order gradient the first-order kernels do not give)"
                )
            if separate_givers:
                raise ValueError(
                    "incentive_update='coupled' builds every θ̂ from all givers' incentives; "
                    "separate_givers=True contradicts it (leave it None)"
                )
            separate_givers = False
        if cost_units not in COST_UNITS:
            raise ValueError(f"cost_units must be 'incentive' or 'sigmoid', got {cost_units!r}")
        if outer_epsilon is not None:
            if isinstance(outer_epsilon, bool) or not isinstance(outer_epsilon, (int, float)):
                raise ValueError(f"outer_epsilon must be None or a number in [0, 1], got {outer_epsilon!r}")
            if not 0.0 <= outer_epsilon <= 1.0:
                raise ValueError(f"outer_epsilon must be in [0, 1], got {outer_epsilon}")
            outer_epsilon = float(outer_epsilon)
        self.lookahead_mode = lookahead_mode
        self.incentive_update = incentive_update
        self.outer_epsilon = outer_epsilon
        self.cost_units = cost_units
        F.check_coefficients(
            lookahead_lr=lookahead_lr, gamma=gamma, entropy_coeff=entropy_coeff, cost_coeff=cost_coeff
        )
        self.policy_net = policy_net
        self.incentive_net: IncentiveNet = find_submodule(incentive_network, IncentiveNet)
        if self.policy_net.n_agents != self.incentive_net.n_agents:
            raise ValueError(
                f"policy has {self.policy_net.n_agents} agents but the incentive function has "
                f"{self.incentive_net.n_agents}"
            )
        if self.policy_net.param_shape != self.incentive_net.param_shape:
            raise ValueError(
                f"policy and incentive parameters must share their seed dims, got "
                f"{self.policy_net.param_shape} and {self.incentive_net.param_shape}"
            )
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(incentive_network, "incentive_network")
        self.lookahead_lr = float(lookahead_lr)
        self.gamma = float(gamma)
        self.entropy_coeff = float(entropy_coeff)
        self.cost_coeff = float(cost_coeff)
        self.act_transforms = list(act_transforms)
        self.learn_transforms = list(learn_transforms)
        self.lookahead_models_adversary = bool(lookahead_models_adversary)
        n = self.policy_net.n_agents
        self.separate_givers = (n > 2) if separate_givers is None else bool(separate_givers)
        self.n_agents = n
        self.n_param_dims = len(self.policy_net.param_shape)
        #: compute the diagnostics (incentive given, lookahead step norm) in ``forward``;
        #: trainers that do not log them every iteration switch this off to save time
        self.diagnostics = True

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator in LIO
        pass

    # ------------------------------------------------------------------ data
    def _read(self, td: TensorDictBase):
        k = self.tensor_keys
        obs = td.get(k.observation)
        action = td.get(k.action)
        reward = td.get(("next", *_as_tuple(k.reward)))
        if reward.dim() == action.dim() + 1:
            reward = reward.squeeze(-1)
        valid = td.get(k.valid, None)
        if valid is None:
            valid = F.valid_mask(td.get(("next", *_as_tuple(k.done))))
        elif valid.dim() == action.dim():
            valid = valid.squeeze(-1)
        return obs, action, reward.to(obs.dtype), valid.bool()

    # ----------------------------------------------------------- transforms
    def _replay_act(self, incentive: torch.Tensor, td: TensorDictBase, obs, action) -> torch.Tensor:
        # the gift step of the shared act step (pimbot_rl.transforms.act), replayed on incentives
        # recomputed from η on the recorded (executed) joint action
        if not self.act_transforms:
            return incentive
        recorded = td.get(self.tensor_keys.incentive, None)
        return ActPipeline(self.act_transforms).replay(obs, action, incentive, recorded)

    def _learn_view(self, incentive: torch.Tensor, reward: torch.Tensor, model: bool):
        """Apply learn-time transforms to ``[G, *B, T, N, N]`` incentives and ``[G?, *B, T, N]`` rewards.

        Returns the learning reward ``[.., T, N]`` (extrinsic + received) and the per-agent
        objective scale (``None`` when no transform sets one).
        """
        transforms = [
            t
            for t in self.learn_transforms
            if not (model and getattr(t, "adversarial", False) and not self.lookahead_models_adversary)
        ]
        scale = None
        if transforms:
            shape = incentive.shape[:-2]
            data = {
                keys.INCENTIVE: incentive,
                keys.REWARD: reward.unsqueeze(-1).expand(*shape, self.n_agents, 1),
                keys.OBJECTIVE_SCALE: torch.ones(
                    (*shape, self.n_agents, 1), dtype=reward.dtype, device=reward.device
                ),
                keys.LEAD_DIMS: 1,
            }
            for t in transforms:
                data = t.apply_to(data)
            incentive = data[keys.INCENTIVE]
            reward = data[keys.REWARD].squeeze(-1)
            scale = data[keys.OBJECTIVE_SCALE].squeeze(-1)
        received = incentive.sum(-2)  # column sums: what every recipient gets (diag is zero)
        return reward + received, scale

    def _has_hidden_transforms(self) -> bool:
        return (not self.lookahead_models_adversary) and any(
            getattr(t, "adversarial", False) for t in self.learn_transforms
        )

    # ----------------------------------------------------------- objectives
    def _inner_objective(self, params, obs, action, learning_reward, valid, scale, n_param_dims):
        """Per-agent J = Σ_t logπ(a_t)·G_t + c_H·H_t (times the objective scale), ``[*P, N]``."""
        probs = self.policy_net.functional(params, obs, n_param_dims=n_param_dims)
        logp, entropy = F.log_prob_and_entropy(probs, action)
        returns = F.discounted_returns(learning_reward, self.gamma, valid)
        per_step = (logp * returns + self.entropy_coeff * entropy) * valid.unsqueeze(-1)
        if scale is not None:
            per_step = per_step * scale  # reverse policy: the whole objective changes sign
        return F.reduce_episodes(per_step, n_param_dims, 1)

    def recompute_incentive(self, td: TensorDictBase) -> torch.Tensor:
        """Incentives sent on ``td``, recomputed from η (with graph) after act-time replay."""
        obs, action, _, _ = self._read(td)
        inc = self.incentive_net.functional(self.incentive_net.parameter_list(), obs, action)
        return self._replay_act(inc, td, obs, action)

    def lookahead(self, tau: TensorDictBase, differentiable: bool = True) -> Lookahead:
        """Step 2 of LIO on τ: the differentiable one-step policy update of every agent.

        Returns a :class:`Lookahead` holding θ̂ as the givers model it (with graph to η) and
        the θ̂ every agent actually reaches (detached), used to collect τ̂. With
        ``differentiable=False`` the givers' model carries no graph (values only): what the
        coupled update needs, since :meth:`giver_losses` rebuilds the graph for every giver.
        """
        obs, action, reward, valid = self._read(tau)
        with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
            inc = self.incentive_net.functional(self.incentive_net.parameter_list(), obs, action)
            inc = self._replay_act(inc, tau, obs, action)
        theta = self.policy_net.parameter_list()
        beta = self.lookahead_lr
        p = self.n_param_dims

        if self.separate_givers:
            g = self.n_agents
            det = inc.detach()
            # copy i: only giver i's row keeps its graph, the other givers' incentives are constants
            own = (inc - det).movedim(-2, 0)  # [G=i, *B, T, N(j)]
            rows = torch.eye(g, dtype=inc.dtype, device=inc.device)
            rows = rows.view(g, *([1] * (inc.dim() - 2)), g, 1)
            matrices = det.unsqueeze(0) + rows * own.unsqueeze(-2)
        else:
            g = 1
            matrices = inc.unsqueeze(0)
        learning_reward, scale = self._learn_view(matrices, reward.unsqueeze(0), model=True)
        if not differentiable:
            la = self._first_order_lookahead(
                obs, action, reward, valid, inc, matrices, learning_reward, scale, g
            )
            return la._replace(incentive=inc.detach(), inner=None, objective=la.objective.detach())
        if self.lookahead_mode == "first_order":
            return self._first_order_lookahead(
                obs, action, reward, valid, inc, matrices, learning_reward, scale, g
            )
        theta_in = [_expand_front(t, g) for t in theta]
        j_model = self._inner_objective(
            theta_in,
            obs.unsqueeze(0),
            action.unsqueeze(0),
            learning_reward,
            valid.unsqueeze(0),
            scale,
            p + 1,
        )
        grads = torch.autograd.grad(j_model.sum(), theta_in, create_graph=True)
        model_params = F.sgd_step(theta_in, grads, beta)

        if self._has_hidden_transforms():
            j_actual, next_params = self._actual_step(obs, action, reward, valid, inc)
        else:
            j_actual = j_model[0]
            next_params = [t[0].detach() for t in model_params]
        return Lookahead(model_params, next_params, inc, j_actual, g)

    def _actual_step(self, obs, action, reward, valid, inc):
        """θ̂ every agent actually reaches when hidden (adversarial) learn-time transforms apply."""
        theta, p, beta = self.policy_net.parameter_list(), self.n_param_dims, self.lookahead_lr
        lr_actual, scale_actual = self._learn_view(
            inc.detach().unsqueeze(0), reward.unsqueeze(0), model=False
        )
        j_actual = self._inner_objective(
            theta, obs, action, lr_actual[0], valid, None if scale_actual is None else scale_actual[0], p
        )
        grads_actual = torch.autograd.grad(j_actual.sum(), theta, retain_graph=True)
        return j_actual, [(t + beta * gr).detach() for t, gr in zip(theta, grads_actual)]

    def _first_order_lookahead(self, obs, action, reward, valid, inc, matrices, learning_reward, scale, g):
        theta = self.policy_net.parameter_list()
        p, beta = self.n_param_dims, self.lookahead_lr
        # θ̂ of the givers' model: values only (copy 0: every copy has the same values)
        lr0 = learning_reward[0].detach()
        sc0 = None if scale is None else scale[0]
        j_model = self._inner_objective(theta, obs, action, lr0, valid, sc0, p)
        grads = torch.autograd.grad(j_model.sum(), theta, retain_graph=True)
        model_params = [(t + beta * gr).detach() for t, gr in zip(theta, grads)]
        if self._has_hidden_transforms():
            j_actual, next_params = self._actual_step(obs, action, reward, valid, inc)
        else:
            j_actual, next_params = j_model, model_params
        inner = (obs, action, valid, learning_reward, scale)
        return Lookahead(model_params, next_params, inc, j_actual, g, inner)

    def _first_order_incentive_loss(self, post: TensorDictBase, la: Lookahead) -> torch.Tensor:
        obs_h, action_h, reward_h, valid_h = self._read(post)
        obs, action, valid, learning_reward, scale = la.inner
        g, n, p, beta = la.n_copies, self.n_agents, self.n_param_dims, self.lookahead_lr
        with torch.no_grad():
            value = self._outer_value(
                [t.unsqueeze(0) for t in la.model_params], obs_h, action_h, reward_h, valid_h, 1
            )
            # c_i = ∇θ̂ loss_i = -Σ_t̂ Ĝ^i ∇θ̂ log π̂ / n_ep, so D_t = ∇θ log π(a_t)·c_i = -Σ_t̂ K(t, t̂) Ĝ^i_t̂ / n_ep
            # with K the per-agent kernel between the gradients at θ on τ and at θ̂ on τ̂
            theta = [t.detach() for t in self.policy_net.parameter_list()]
            kernel = gradient_kernel(
                self.policy_net.log_prob_grad_features(theta, obs, action),
                self.policy_net.log_prob_grad_features(
                    la.model_params, obs_h, action_h, epsilon=self.outer_epsilon
                ),
            )  # [P·N(j), R, R̂]
            ret_h = F.discounted_returns(reward_h, self.gamma, valid_h) * valid_h.unsqueeze(
                -1
            )  # [*P, *E, T̂, N(i)]
            n_ep = _n_episodes(valid_h, p)
            weights = ret_h.flatten(p, -2)  # [*P, R̂, N(i)]
            weights = weights.unsqueeze(p).expand(
                *weights.shape[:p], n, *weights.shape[p:]
            )  # [*P, N(j), R̂, N(i)]
            d = -torch.bmm(kernel, weights.reshape(-1, *weights.shape[-2:])) / n_ep  # [P·N(j), R, N(i)]
            d = d.view(*obs.shape[:p], n, -1, n)  # [*P, N(j), R, N(i)]
            d = d * (~torch.eye(n, dtype=torch.bool, device=d.device)).to(d.dtype).unsqueeze(-2)  # c_i^i = 0
            # [*P, N(j), R, N(i)] -> per copy: [G, *P, R, N(j)]
            d = d.movedim(-1, 0) if g > 1 else d.sum(-1, keepdim=True).movedim(-1, 0)
            d = d.movedim(p + 1, -1).reshape(g, *obs.shape[:-2], n)  # [G, *P, *E, T, N(j)]
        returns = F.discounted_returns(learning_reward, self.gamma, valid.unsqueeze(0))  # graph to η
        per_step = d * returns * valid.unsqueeze(0).unsqueeze(-1)
        if scale is not None:
            per_step = per_step * scale
        surrogate = beta * F.reduce_episodes(per_step, p + 1, 1).sum()
        # the value of Σ_i loss_i, the gradient of the bilevel objective
        return value + (surrogate - surrogate.detach())

    def _outer_value(
        self, theta_hat, obs, action, reward, valid, g, giver: int | None = None
    ) -> torch.Tensor:
        """Σ_i loss_i with θ̂ given as ``g`` giver copies (only loss_giver if ``giver`` is given)."""
        n, p = self.n_agents, self.n_param_dims
        logp_all = self.policy_net.functional_log_probs(
            theta_hat, obs.unsqueeze(0), epsilon=self.outer_epsilon, n_param_dims=p + 1
        )
        index = action.unsqueeze(0).expand(g, *action.shape).unsqueeze(-1)
        logp = torch.gather(logp_all, -1, index.expand(*logp_all.shape[:-1], 1)).squeeze(-1)
        logp = logp * valid.unsqueeze(-1)
        returns = F.discounted_returns(reward, self.gamma, valid)  # giver's extrinsic return
        if g == 1:
            lp = logp[0]
            others = lp.sum(-1, keepdim=True) - lp  # Σ_{j≠i} log π_j, for every giver i
        else:
            offdiag = (~torch.eye(n, dtype=torch.bool, device=logp.device)).to(logp.dtype)
            offdiag = offdiag.view(n, *([1] * (logp.dim() - 2)), n)
            others = (logp * offdiag).sum(-1).movedim(0, -1)  # [*B, T, N(i)]
        per_giver = F.reduce_episodes(-(others * returns), p, 1)  # [*P, N(i)]
        return per_giver.sum() if giver is None else per_giver[..., giver].sum()

    def acting_policy(self, lookahead: Lookahead) -> PolicyNet:
        """A copy of the policy network holding θ̂ (``lookahead.next_params``), to collect τ̂.

        The original network keeps θ untouched: the lookahead's graph still refers to it until
        the incentive loss has been differentiated (only then does :meth:`apply_update` move θ).
        """
        policy = copy.deepcopy(self.policy_net)
        with torch.no_grad():
            for p, new in zip(policy.parameter_list(), lookahead.next_params):
                p.copy_(new)
        return policy

    def apply_update(self, lookahead: Lookahead) -> None:
        """Step 5 of LIO: θ ← θ̂ (in place, keeping the Parameter objects)."""
        with torch.no_grad():
            for p, new in zip(self.policy_net.parameter_list(), lookahead.next_params):
                p.copy_(new)

    def incentive_loss(self, post: TensorDictBase, lookahead: Lookahead) -> torch.Tensor:
        """Σ_i loss_i, loss_i = -Σ_{j≠i} Σ_t log π_θ̂j(â_t^j | ô_t^j) · Ĝ_t^{i,env}(τ̂)."""
        if lookahead.inner is not None:
            return self._first_order_incentive_loss(post, lookahead)
        obs, action, reward, valid = self._read(post)
        return self._outer_value(lookahead.model_params, obs, action, reward, valid, lookahead.n_copies)

    def cost_loss(self, lookahead: Lookahead, tau: TensorDictBase) -> torch.Tensor:
        """Σ_i Σ_t γ^t Σ_{j≠i} |r_ηi^j(t)| on τ, times ``cost_coeff``."""
        if self.cost_coeff == 0.0:
            return torch.zeros((), dtype=lookahead.incentive.dtype, device=lookahead.incentive.device)
        _, _, _, valid = self._read(tau)
        return self._cost(lookahead.incentive, valid).sum()

    def _cost(self, inc: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Per-giver cost of giving ``[*P, N(i)]`` of ``[*B, T, N, N]`` incentives (``cost_units``)."""
        disc = F.discount_weights(inc.shape[-3], self.gamma, inc.dtype, inc.device)
        per_step = inc.abs().sum(-1) * (disc.unsqueeze(-1) * valid.unsqueeze(-1))
        coeff = self.cost_coeff / (self.incentive_net.r_max if self.cost_units == "sigmoid" else 1.0)
        return coeff * F.reduce_episodes(per_step, self.n_param_dims, 1)

    def giver_losses(
        self,
        tensordict: TensorDictBase,
        giver: int,
        policy_params: Sequence[torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loss_giver, cost_giver)`` of the coupled rule, rebuilt at the current parameters.

        θ̂ of every recipient is recomputed from ``policy_params`` (default: θ) and the
        incentives of *all* givers at the current η (their real networks, act-time replay
        applied), with ``create_graph=True``; loss_giver is giver's outer loss through that θ̂
        on τ̂, cost_giver its cost of giving on τ. Both carry graph to η and to
        ``policy_params``: differentiating loss_giver with respect to every η and θ is one step
        of the reference's ``Adam.minimize(loss_i)`` (docs/SCIENCE.md §3). Summed over seeds.

        Args:
            tensordict: τ and τ̂ under the ``pre`` / ``post`` keys.
            giver: the agent whose losses are returned.
            policy_params: the policy parameters to build θ̂ from (the coupled update passes the
                working copy that the previous givers' optimisers have moved).
        """
        if isinstance(giver, bool) or not isinstance(giver, int) or not 0 <= giver < self.n_agents:
            raise ValueError(f"giver must be an agent index in [0, {self.n_agents}), got {giver!r}")
        pre = tensordict.get(self.tensor_keys.pre)
        post = tensordict.get(self.tensor_keys.post)
        obs, action, reward, valid = self._read(pre)
        inc = self.incentive_net.functional(self.incentive_net.parameter_list(), obs, action)
        inc = self._replay_act(inc, pre, obs, action)
        learning_reward, scale = self._learn_view(inc.unsqueeze(0), reward.unsqueeze(0), model=True)
        theta = self.policy_net.parameter_list() if policy_params is None else list(policy_params)
        p = self.n_param_dims
        theta_in = [t.unsqueeze(0) for t in theta]
        j_model = self._inner_objective(
            theta_in, obs.unsqueeze(0), action.unsqueeze(0), learning_reward, valid.unsqueeze(0), scale, p + 1
        )
        grads = torch.autograd.grad(j_model.sum(), theta_in, create_graph=True)
        theta_hat = F.sgd_step(theta_in, grads, self.lookahead_lr)
        obs_h, action_h, reward_h, valid_h = self._read(post)
        loss = self._outer_value(theta_hat, obs_h, action_h, reward_h, valid_h, 1, giver=giver)
        if self.cost_coeff == 0.0:
            cost = torch.zeros((), dtype=loss.dtype, device=loss.device)
        else:
            cost = self._cost(inc, valid)[..., giver].sum()
        return loss, cost

    def forward(self, tensordict: TensorDictBase, lookahead: Lookahead | None = None) -> TensorDictBase:
        """Compute the LIO losses from ``tensordict[pre]`` (τ) and ``tensordict[post]`` (τ̂).

        Args:
            tensordict: holds τ and τ̂ under the ``pre`` / ``post`` keys.
            lookahead: the result of :meth:`lookahead` on τ, if already computed (the trainer
                needs it to collect τ̂); recomputed otherwise.
        """
        pre = tensordict.get(self.tensor_keys.pre)
        post = tensordict.get(self.tensor_keys.post)
        la = lookahead if lookahead is not None else self.lookahead(pre)
        loss_incentive = self.incentive_loss(post, la)
        loss_cost = self.cost_loss(la, pre)
        out = {"loss_actor": -la.objective.sum(), "loss_incentive": loss_incentive, "loss_cost": loss_cost}
        if self.diagnostics:
            with torch.no_grad():
                _, _, _, valid = self._read(pre)
                steps = valid.sum().clamp(min=1)
                out["incentive_given_mean"] = (la.incentive.sum(-1) * valid.unsqueeze(-1)).sum() / (
                    steps * self.n_agents
                )
                out["lookahead_step_norm"] = torch.sqrt(
                    sum(
                        ((a - b) ** 2).sum() for a, b in zip(la.next_params, self.policy_net.parameter_list())
                    )
                )
        return TensorDict(out, batch_size=[])


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def _n_episodes(valid: torch.Tensor, n_param_dims: int) -> int:
    """Episodes per parameter slice of a ``[*P, *E, T]`` batch (the divisor of :func:`reduce_episodes`)."""
    n = 1
    for size in valid.shape[n_param_dims:-1]:
        n *= size
    return n
