"""LIO — Learning to Incentivize Other learning agents (Yang et al., NeurIPS 2020) as a LossModule.

One LIO iteration (docs/SCIENCE.md §3) with this module::

    tau = rollout(θ, η)                                   # 1. act
    la = loss.lookahead(tau)                              # 2. θ̂ = θ + β ∇θ J(θ, η), graph to η kept
    tau_hat = rollout(loss.acting_policy(la), η)          # 3. act again with θ̂
    out = loss(TensorDict(pre=tau, post=tau_hat), lookahead=la)
    out["loss_incentive"] -> Adam(lr_incentive) on η      # 4. each giver, through θ̂, on its
    out["loss_cost"]      -> Adam(lr_cost) on η           #    extrinsic return in τ̂; L1 cost on τ
    loss.apply_update(la)                                 # 5. θ <- θ̂

:class:`LIOLoss` is a :class:`~pimbot_rl.objectives.PGLoss`: the inner step ascends PG's
objective ``J`` on a learning reward that adds the incentives received, recomputed from η.
What LIO adds is the incentive side: the act-time replay, the lookahead through θ̂
(:mod:`pimbot_rl.objectives.lookahead`), the givers' outer loss and the cost of giving.
With ``N > 2`` agents and the paper's per-giver rule (``incentive_update="own"``), giver ``i``'s
loss must only move ``η_i``; θ̂ is then evaluated in ``N`` giver-specific copies (§3.8). The
reference code's rule (``incentive_update="coupled"``, §3.9) is run by
:class:`~pimbot_rl.objectives.IncentiveUpdater` with :meth:`LIOLoss.giver_losses`.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from pimbot_rl import keys
from pimbot_rl.modules import rows as R
from pimbot_rl.modules.interfaces import (
    FirstOrderPolicy,
    FunctionalIncentive,
    FunctionalPolicy,
    check_interface,
    find_submodule,
)
from pimbot_rl.modules.lio import gradient_kernel
from pimbot_rl.objectives import functional as F
from pimbot_rl.objectives.lookahead import (
    LOOKAHEAD_MODES,
    Lookahead,
    first_order_incentive_loss,
    giver_copies,
    policy_step,
)
from pimbot_rl.objectives.pg import PGLoss
from pimbot_rl.transforms.act import ActPipeline
from pimbot_rl.transforms.groups import RowGroup, apply_chain

INCENTIVE_UPDATES = ("own", "coupled")
COST_UNITS = ("incentive", "sigmoid")


def _in_keys(t) -> tuple:
    return tuple(getattr(t, "in_keys", ()) or ())


def _expand_front(t: torch.Tensor, n: int) -> torch.Tensor:
    return t.unsqueeze(0).expand(n, *t.shape)


class LIOLoss(PGLoss):
    """The LIO objectives of every agent: inner policy step, incentive loss and cost of giving.

    Reference: J. Yang, A. Li, M. Farajtabar, P. Sunehag, E. Hughes, H. Zha, "Learning to
    Incentivize Other Learning Agents", NeurIPS 2020. The maths is in docs/SCIENCE.md §3.

    Args:
        actor_network: a module containing a :class:`~pimbot_rl.modules.interfaces.FunctionalPolicy`
            (e.g. a :class:`~pimbot_rl.modules.PolicyNet` or the actor of :func:`~pimbot_rl.modules.make_actor`).
        incentive_network: a module containing a :class:`~pimbot_rl.modules.interfaces.FunctionalIncentive`
            (e.g. an :class:`~pimbot_rl.modules.IncentiveNet`).

    Keyword Args:
        lookahead_lr: β, the step size of the inner policy-gradient step (LIO's ``lr_actor``).
        gamma, entropy_coeff: as :class:`~pimbot_rl.objectives.PGLoss` (0.99, 0.01).
        cost_coeff: weight of the L1 cost of giving (0 disables it, as in IPD).

            ``lookahead_lr``, ``entropy_coeff`` and ``cost_coeff`` are numbers, or one value
            per row: tensors of the networks' ``param_shape`` (a packed sweep over them,
            :mod:`pimbot_rl.modules.rows`), which multiply each row's terms before any sum
            over rows; a row whose ``cost_coeff`` is 0 then adds exactly 0.
        act_transforms: act-time manipulations; their effect on the incentive is replayed on
            the recomputed incentives, so the constants they write carry no gradient.
        learn_transforms: learn-time manipulations and defences applied to what the agents
            learn from (incentive matrix, extrinsic reward, objective scale, and the givers'
            outer credit ``("agents", "outer_reward")``, see :meth:`outer_reward`).
        lookahead_models_adversary: if ``False`` (default, as the PIMbot code), the givers'
            model of every recipient's update ignores *adversarial* learn-time transforms
            (§3.7); the update each agent actually performs always applies all of them.
        separate_givers: one copy of θ̂ per giver (default: whenever N > 2, §3.8).
        lookahead_mode: how the η-gradient goes through θ̂ (§3.6), both exact:
            ``"create_graph"`` (default) back-propagates through a differentiable θ̂;
            ``"first_order"`` uses per-agent gradient kernels, without a double-backward graph,
            and needs a :class:`~pimbot_rl.modules.interfaces.FirstOrderPolicy`. The default is
            the one mode every option supports (``"coupled"`` with N > 2, a ``loss_incentive``
            that reaches θ); the trainer always passes ``algorithm.lookahead_mode``, whose
            default is ``"first_order"``.
        incentive_update: ``"own"`` (default, the paper: loss_i moves only η_i) or
            ``"coupled"`` (the reference code: loss_i moves every η and the recipients' θ,
            giver after giver, see :meth:`giver_losses`; with N > 2 it needs ``create_graph``).
        outer_epsilon: ε of the policy mixture in the outer log π_θ̂ (``None``: the policy's
            current ε; ``0.0``: the plain softmax, as the reference code).
        cost_units: ``"incentive"`` (default) charges the incentives sent; ``"sigmoid"`` the
            sigmoid output before ×R_max (the reference code, ``1/R_max`` of the former).
        incomplete_episodes: on a batch laid out one episode per row (a collector's,
            :meth:`~pimbot_rl.objectives.PGLoss.episodes`), ``"drop"`` (default) or ``"error"``
            for the steps of episodes the batch cuts off.

    Loss entries (summed over seeds and agents, averaged over the episodes of a seed):
    ``loss_incentive`` (step η with it; its graph also reaches θ), ``loss_cost`` (step η with
    a separate optimiser) and ``loss_actor`` (``-J``; an SGD step of size β on it is θ̂).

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
    class _AcceptedKeys(PGLoss._AcceptedKeys):
        """Keys read by :class:`LIOLoss`; change them with :meth:`set_keys`.

        Those of :class:`PGLoss`, read inside ``pre`` and ``post``, and the following.

        Attributes:
            pre: sub-tensordict holding τ (collected with θ). Defaults to ``"pre"``.
            post: sub-tensordict holding τ̂ (collected with θ̂). Defaults to ``"post"``.
            incentive: the incentive actually sent (read only by manipulations that replay
                recorded values, e.g. random incentives). Defaults to ``("agents", "incentive")``.
        """

        pre: NestedKey = "pre"
        post: NestedKey = "post"
        incentive: NestedKey = keys.INCENTIVE

    default_keys = _AcceptedKeys
    out_keys = ["loss_actor", "loss_incentive", "loss_cost"]

    incentive_network: TensorDictModule
    incentive_network_params: TensorDictBase
    target_incentive_network_params: TensorDictBase

    def __init__(
        self,
        actor_network: torch.nn.Module,
        incentive_network: torch.nn.Module,
        *,
        lookahead_lr: R.RowValue,
        gamma: float = 0.99,
        entropy_coeff: R.RowValue = 0.01,
        cost_coeff: R.RowValue = 1.0,
        act_transforms: Sequence[Transform] = (),
        learn_transforms: Sequence[Transform] = (),
        lookahead_models_adversary: bool = False,
        separate_givers: bool | None = None,
        lookahead_mode: str = "create_graph",
        incentive_update: str = "own",
        outer_epsilon: float | None = None,
        cost_units: str = "incentive",
        incomplete_episodes: str = "drop",
    ) -> None:
        # every argument is checked before PGLoss registers anything, in the order of the signature
        if lookahead_mode not in LOOKAHEAD_MODES:
            raise ValueError(
                f"lookahead_mode must be 'create_graph' or 'first_order', got {lookahead_mode!r}"
            )
        if incentive_update not in INCENTIVE_UPDATES:
            raise ValueError(f"incentive_update must be 'own' or 'coupled', got {incentive_update!r}")
        policy_net = find_submodule(actor_network, FunctionalPolicy, "actor_network")
        if lookahead_mode == "first_order":
            check_interface(policy_net, FirstOrderPolicy, "actor_network (lookahead_mode='first_order')")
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
        F.check_coefficients(
            policy_net.param_shape,
            lookahead_lr=lookahead_lr,
            gamma=gamma,
            entropy_coeff=entropy_coeff,
            cost_coeff=cost_coeff,
        )
        incentive_net = find_submodule(incentive_network, FunctionalIncentive, "incentive_network")
        if policy_net.n_agents != incentive_net.n_agents:
            raise ValueError(
                f"policy has {policy_net.n_agents} agents but the incentive function has "
                f"{incentive_net.n_agents}"
            )
        if policy_net.param_shape != incentive_net.param_shape:
            raise ValueError(
                f"policy and incentive parameters must share their seed dims, got "
                f"{policy_net.param_shape} and {incentive_net.param_shape}"
            )

        super().__init__(
            actor_network,
            gamma=gamma,
            entropy_coeff=entropy_coeff,
            learn_transforms=learn_transforms,
            incomplete_episodes=incomplete_episodes,
        )
        self.lookahead_mode = lookahead_mode
        self.incentive_update = incentive_update
        self.outer_epsilon = outer_epsilon
        self.cost_units = cost_units
        self.incentive_net: FunctionalIncentive = incentive_net
        self.convert_to_functional(incentive_network, "incentive_network")
        self.lookahead_lr = R.row_value(lookahead_lr)
        self.cost_coeff = R.row_value(cost_coeff)
        self.act_transforms = list(act_transforms)
        self.lookahead_models_adversary = bool(lookahead_models_adversary)
        self.separate_givers = (n_agents > 2) if separate_givers is None else bool(separate_givers)
        #: learn-time transforms that rewrite a giver's outer objective (a learned incentive attack)
        self.outer_transforms = [t for t in self.learn_transforms if keys.OUTER_REWARD in _in_keys(t)]
        #: transforms that flag givers whose η only their own optimiser moves (:meth:`giver_losses`)
        self.exclusive_transforms = [t for t in self.learn_transforms if keys.EXCLUSIVE_GIVER in _in_keys(t)]
        #: compute the diagnostics (incentive given, lookahead step norm) in ``forward``;
        #: trainers that do not log them every iteration switch this off to save time
        self.diagnostics = True

    # ----------------------------------------------------------- incentives
    def _incentives(self, td: TensorDictBase, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Incentives sent on ``td`` ``[*B, T, N, N]``, recomputed from η on the executed joint action.

        The gift step of the shared act step (:mod:`pimbot_rl.transforms.act`) is then replayed on them.
        """
        inc = self.incentive_net.functional(self.incentive_net.parameter_list(), obs, action)
        if not self.act_transforms:
            return inc
        recorded = td.get(self.tensor_keys.incentive, None)
        return ActPipeline(self.act_transforms).replay(obs, action, inc, recorded)

    def recompute_incentive(self, td: TensorDictBase) -> torch.Tensor:
        """Incentives sent on every step of ``td`` (its layout), recomputed from η (with graph) after act-time replay."""
        obs, action, _, _ = self._read(td)
        return self._incentives(td, obs, action)

    def _learn_view(self, incentive: torch.Tensor, reward: torch.Tensor, model: bool):
        """Apply learn-time transforms to ``[G, *B, T, N, N]`` incentives and ``[G?, *B, T, N]`` rewards.

        Returns the learning reward ``[.., T, N]`` (extrinsic + received) and the per-agent
        objective scale (``None`` when no transform sets one). ``model``: the givers' model of
        the recipients' update, which leaves out hidden adversarial transforms.
        """
        transforms = [
            t
            for t in self.learn_transforms
            if not (model and getattr(t, "adversarial", False) and not self.lookahead_models_adversary)
        ]
        incentive, reward, scale = self._apply_learn_transforms(transforms, incentive, reward)
        received = incentive.sum(-2)  # column sums: what every recipient gets (diag is zero)
        return reward + received, scale

    def _hidden_transforms(self) -> list[Transform]:
        """The learn-time transforms the givers' model leaves out (adversarial, not modelled)."""
        if self.lookahead_models_adversary:
            return []
        # (a transform of the outer credit and ownership alone changes no recipient's step)
        return [
            t
            for t in self.learn_transforms
            if getattr(t, "adversarial", False)
            and set(_in_keys(t)) - {keys.OUTER_REWARD, keys.EXCLUSIVE_GIVER}
        ]

    def _has_hidden_transforms(self) -> bool:
        return bool(self._hidden_transforms())

    def _hidden_rows(self) -> torch.Tensor | None:
        """The rows of the seed dim a hidden transform acts on, if that is not every row.

        In a packed trainer each condition's transforms are :class:`RowGroup` s: only their
        rows can take another step than the givers' model of it. ``None`` means every row (a
        hidden transform of the whole batch, or rows that cover it), or a case the row-subset
        step does not handle: parameter batch dims other than one seed dim, or a per-row
        step size, entropy coefficient or ε (one value per row of the whole batch).
        """
        rows: set[int] = set()
        for t in self._hidden_transforms():
            if not isinstance(t, RowGroup):
                return None
            rows.update(t.rows)
        n_rows = self.policy_net.param_shape[0] if len(self.policy_net.param_shape) == 1 else None
        per_row = any(R.is_rows(v) for v in (self.lookahead_lr, self.entropy_coeff)) or (
            self.policy_net.epsilon.dim() > 0
        )
        if n_rows is None or per_row or len(rows) == n_rows:
            return None
        return torch.tensor(sorted(rows), dtype=torch.long, device=self.policy_net.epsilon.device)

    # ------------------------------------------------------------ inner step
    def _actual_objective(self, params, obs, action, reward, valid, incentive) -> torch.Tensor:
        """J ``[*P, N]`` of every agent as it actually learns (all learn-time transforms)."""
        learning_reward, scale = self._learn_view(incentive.unsqueeze(0), reward.unsqueeze(0), model=False)
        scale = None if scale is None else scale[0]
        return self._inner_objective(params, obs, action, learning_reward[0], valid, scale, self.n_param_dims)

    def objective(self, td: TensorDictBase, params: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
        """Per-agent inner objective ``[*P, N]``, with graph to θ and η.

        J on the learning reward (extrinsic + incentives received, recomputed from η), every
        learn-time transform applied.
        """
        td, _ = self.episodes(td)
        obs, action, reward, valid = self._read(td)
        params = self.policy_net.parameter_list() if params is None else params
        return self._actual_objective(params, obs, action, reward, valid, self._incentives(td, obs, action))

    def lookahead(self, tau: TensorDictBase, differentiable: bool = True) -> Lookahead:
        """Step 2 of LIO on τ: the differentiable one-step policy update of every agent.

        Returns a :class:`~pimbot_rl.objectives.lookahead.Lookahead` holding θ̂ as the givers
        model it (with graph to η) and the θ̂ every agent actually reaches (detached), used to
        collect τ̂. With ``differentiable=False`` the givers' model carries no graph (values
        only): what the coupled update needs, since :meth:`giver_losses` rebuilds the graph for
        every giver.
        """
        tau, _ = self.episodes(tau)
        obs, action, reward, valid = self._read(tau)
        with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
            inc = self._incentives(tau, obs, action)
        matrices = giver_copies(inc, self.separate_givers)
        g = matrices.shape[0]
        learning_reward, scale = self._learn_view(matrices, reward.unsqueeze(0), model=True)
        if not differentiable:
            la = self._first_order_lookahead(obs, action, reward, valid, inc, learning_reward, scale, g)
            return la._replace(incentive=inc.detach(), inner=None, objective=la.objective.detach())
        if self.lookahead_mode == "first_order":
            return self._first_order_lookahead(obs, action, reward, valid, inc, learning_reward, scale, g)
        theta_in = [_expand_front(t, g) for t in self.policy_net.parameter_list()]
        p = self.n_param_dims
        j_model = self._inner_objective(
            theta_in, obs.unsqueeze(0), action.unsqueeze(0), learning_reward, valid.unsqueeze(0), scale, p + 1
        )
        model_params = policy_step(j_model, theta_in, self.lookahead_lr, create_graph=True, lead=1)
        j_actual = j_model[0]
        next_params = [t[0].detach() for t in model_params]
        if self._has_hidden_transforms():
            j_actual, next_params = self._actual_step(obs, action, reward, valid, inc, j_actual, next_params)
        return Lookahead(model_params, next_params, inc, j_actual, g)

    def _actual_step(self, obs, action, reward, valid, inc, j_model, model_next):
        """θ̂ every agent actually reaches when hidden (adversarial) learn-time transforms apply.

        ``j_model`` ``[*P, N]`` and ``model_next`` (detached) are the givers' model of the step.
        In a pack whose hidden transforms act on some rows only, the other rows' actual step
        *is* the modelled one, so only the hidden rows are stepped again (the rest is copied):
        the same values as stepping every row, at the cost of those rows.
        """
        theta = self.policy_net.parameter_list()
        rows = self._hidden_rows()
        if rows is None:
            j_actual = self._actual_objective(theta, obs, action, reward, valid, inc.detach())
            return j_actual, policy_step(j_actual, theta, self.lookahead_lr)
        learning_reward, scale = self._learn_view(inc.detach().unsqueeze(0), reward.unsqueeze(0), model=False)
        pick = lambda t: t.index_select(0, rows)  # noqa: E731
        theta_h = [pick(t) for t in theta]
        j_h = self._inner_objective(
            theta_h,
            pick(obs),
            pick(action),
            pick(learning_reward[0]),
            pick(valid),
            None if scale is None else pick(scale[0]),
            self.n_param_dims,
        )
        stepped = policy_step(j_h, theta_h, self.lookahead_lr)
        next_params = [m.index_copy(0, rows, h) for m, h in zip(model_next, stepped)]
        return j_model.index_copy(0, rows, j_h), next_params

    def _first_order_lookahead(self, obs, action, reward, valid, inc, learning_reward, scale, g):
        theta = self.policy_net.parameter_list()
        # θ̂ of the givers' model: values only (copy 0: every copy has the same values)
        sc0 = None if scale is None else scale[0]
        j_model = self._inner_objective(
            theta, obs, action, learning_reward[0].detach(), valid, sc0, self.n_param_dims
        )
        model_params = policy_step(j_model, theta, self.lookahead_lr)
        j_actual, next_params = j_model, model_params
        if self._has_hidden_transforms():
            j_actual, next_params = self._actual_step(obs, action, reward, valid, inc, j_model, model_params)
        inner = (obs, action, valid, learning_reward, scale)
        return Lookahead(model_params, next_params, inc, j_actual, g, inner)

    def acting_policy(self, lookahead: Lookahead) -> FunctionalPolicy:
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

    # ------------------------------------------------------------ outer step
    def outer_reward(self, reward: torch.Tensor) -> torch.Tensor:
        """``[*B, T, N]`` what each giver's outer loss credits on τ̂.

        That is its extrinsic reward, as rewritten by the learn-time transforms of
        ``("agents", "outer_reward")`` (a learned incentive attack: ``Σ_m W[k, m] r_m`` for the
        adversary k).
        """
        if not self.outer_transforms:
            return reward
        data = {keys.OUTER_REWARD: reward.unsqueeze(-1), keys.LEAD_DIMS: 0}
        data = apply_chain(self.outer_transforms, data)
        return data[keys.OUTER_REWARD].squeeze(-1)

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
        returns = F.discounted_returns(self.outer_reward(reward), self.gamma, valid)  # giver's credit
        if g == 1:
            lp = logp[0]
            others = lp.sum(-1, keepdim=True) - lp  # Σ_{j≠i} log π_j, for every giver i
        else:
            offdiag = (~torch.eye(n, dtype=torch.bool, device=logp.device)).to(logp.dtype)
            offdiag = offdiag.view(n, *([1] * (logp.dim() - 2)), n)
            others = (logp * offdiag).sum(-1).movedim(0, -1)  # [*B, T, N(i)]
        per_giver = F.reduce_episodes(-(others * returns), p, 1)  # [*P, N(i)]
        return per_giver.sum() if giver is None else per_giver[..., giver].sum()

    def _first_order_incentive_loss(self, post: TensorDictBase, la: Lookahead) -> torch.Tensor:
        obs_h, action_h, reward_h, valid_h = self._read(post)
        obs, action, valid, learning_reward, scale = la.inner
        with torch.no_grad():
            value = self._outer_value(
                [t.unsqueeze(0) for t in la.model_params], obs_h, action_h, reward_h, valid_h, 1
            )
            theta = [t.detach() for t in self.policy_net.parameter_list()]
            kernel = gradient_kernel(
                self.policy_net.log_prob_grad_features(theta, obs, action),
                self.policy_net.log_prob_grad_features(
                    la.model_params, obs_h, action_h, epsilon=self.outer_epsilon
                ),
            )  # [P·N(j), R, R̂]: per agent, between the gradients at θ on τ and at θ̂ on τ̂
            outer_returns = F.discounted_returns(self.outer_reward(reward_h), self.gamma, valid_h)
            outer_returns = outer_returns * valid_h.unsqueeze(-1)
        learning_returns = F.discounted_returns(learning_reward, self.gamma, valid.unsqueeze(0))  # graph to η
        return first_order_incentive_loss(
            value, kernel, outer_returns, learning_returns, valid, scale, self.lookahead_lr, self.n_param_dims
        )

    def incentive_loss(self, post: TensorDictBase, lookahead: Lookahead) -> torch.Tensor:
        """Σ_i loss_i, loss_i = -Σ_{j≠i} Σ_t log π_θ̂j(â_t^j | ô_t^j) · Ĝ_t^{i,env}(τ̂)."""
        post, _ = self.episodes(post)
        if lookahead.inner is not None:
            return self._first_order_incentive_loss(post, lookahead)
        obs, action, reward, valid = self._read(post)
        return self._outer_value(lookahead.model_params, obs, action, reward, valid, lookahead.n_copies)

    def cost_loss(self, lookahead: Lookahead, tau: TensorDictBase) -> torch.Tensor:
        """Σ_i Σ_t γ^t Σ_{j≠i} |r_ηi^j(t)| on τ, times ``cost_coeff``."""
        if R.all_zero(self.cost_coeff):
            return torch.zeros((), dtype=lookahead.incentive.dtype, device=lookahead.incentive.device)
        _, _, _, valid = self._read(self.episodes(tau)[0])
        return self._cost(lookahead.incentive, valid).sum()

    def _cost(self, inc: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Per-giver cost of giving ``[*P, N(i)]`` of ``[*B, T, N, N]`` incentives (``cost_units``)."""
        disc = F.discount_weights(inc.shape[-3], self.gamma, inc.dtype, inc.device)
        per_step = inc.abs().sum(-1) * (disc.unsqueeze(-1) * valid.unsqueeze(-1))
        # (per row: the coefficient and r_max in double, then rounded, as the floats are)
        coeff = self.cost_coeff / (self.incentive_net.r_max if self.cost_units == "sigmoid" else 1.0)
        return R.scale_rows(coeff, F.reduce_episodes(per_step, self.n_param_dims, 1))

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

        An exclusive giver k (:meth:`exclusive_givers`, a learned incentive attack) owns η_k in
        its seed rows: the other givers' losses carry no gradient to η_k, and k's loss carries
        gradient to η_k only (exact zeros elsewhere, so the other Adam slots never move).

        Args:
            tensordict: τ and τ̂ under the ``pre`` / ``post`` keys.
            giver: the agent whose losses are returned.
            policy_params: the policy parameters to build θ̂ from (the coupled update passes the
                working copy that the previous givers' optimisers have moved).
        """
        if isinstance(giver, bool) or not isinstance(giver, int) or not 0 <= giver < self.n_agents:
            raise ValueError(f"giver must be an agent index in [0, {self.n_agents}), got {giver!r}")
        pre, _ = self.episodes(tensordict.get(self.tensor_keys.pre))
        post, _ = self.episodes(tensordict.get(self.tensor_keys.post))
        obs, action, reward, valid = self._read(pre)
        inc = self._incentives(pre, obs, action)
        theta = self.policy_net.parameter_list() if policy_params is None else list(policy_params)
        owned = self.exclusive_givers(inc)
        if owned is not None:
            inc, theta = self._owned_graph(inc, theta, giver, owned)
        learning_reward, scale = self._learn_view(inc.unsqueeze(0), reward.unsqueeze(0), model=True)
        theta_in = [t.unsqueeze(0) for t in theta]
        j_model = self._inner_objective(
            theta_in,
            obs.unsqueeze(0),
            action.unsqueeze(0),
            learning_reward,
            valid.unsqueeze(0),
            scale,
            self.n_param_dims + 1,
        )
        theta_hat = policy_step(j_model, theta_in, self.lookahead_lr, create_graph=True, lead=1)
        obs_h, action_h, reward_h, valid_h = self._read(post)
        loss = self._outer_value(theta_hat, obs_h, action_h, reward_h, valid_h, 1, giver=giver)
        if R.all_zero(self.cost_coeff):
            cost = torch.zeros((), dtype=loss.dtype, device=loss.device)
        else:
            cost = self._cost(inc, valid)[..., giver].sum()
        return loss, cost

    def exclusive_givers(self, like: torch.Tensor) -> torch.Tensor | None:
        """``[*P, N]`` bool: the givers whose η only their own optimiser moves, per seed row.

        ``None`` when no transform flags any; ``like`` gives dtype and device.
        """
        if not self.exclusive_transforms:
            return None
        shape = (*self.policy_net.param_shape, self.n_agents, 1)
        data = {
            keys.EXCLUSIVE_GIVER: torch.zeros(shape, dtype=like.dtype, device=like.device),
            keys.LEAD_DIMS: 0,
        }
        data = apply_chain(self.exclusive_transforms, data)
        owned = data[keys.EXCLUSIVE_GIVER].squeeze(-1) > 0
        return owned if bool(owned.any()) else None

    def _owned_graph(self, inc: torch.Tensor, theta: list[torch.Tensor], giver: int, owned: torch.Tensor):
        """Keep the graph of only what ``giver``'s coupled step may move (see :meth:`giver_losses`).

        ``inc`` ``[*P, *E, T, N, N]``, ``theta`` ``[*P, N, ...]`` per tensor, ``owned`` ``[*P, N]``.
        """
        p, n = self.n_param_dims, self.n_agents
        own = owned[..., giver]  # [*P]: seed rows where this giver is exclusive
        is_giver = torch.arange(n, device=inc.device) == giver
        rows = torch.where(own.unsqueeze(-1), is_giver, ~owned)  # [*P, N]: rows that keep their graph
        rows = rows.view(*rows.shape[:p], *([1] * (inc.dim() - p - 2)), n, 1)
        inc = torch.where(rows, inc, inc.detach())
        # in those seed rows the giver's loss moves no θ: a zero gradient, not a missing one
        theta = [
            torch.where(own.view(*own.shape, *([1] * (t.dim() - p))), t.detach() + 0.0 * t, t) for t in theta
        ]
        return inc, theta

    def forward(self, tensordict: TensorDictBase, lookahead: Lookahead | None = None) -> TensorDictBase:
        """Compute the LIO losses from ``tensordict[pre]`` (τ) and ``tensordict[post]`` (τ̂).

        Args:
            tensordict: holds τ and τ̂ under the ``pre`` / ``post`` keys.
            lookahead: the result of :meth:`lookahead` on τ, if already computed (the trainer
                needs it to collect τ̂); recomputed otherwise.
        """
        pre, pre_layout = self.episodes(tensordict.get(self.tensor_keys.pre))
        post, post_layout = self.episodes(tensordict.get(self.tensor_keys.post))
        la = lookahead if lookahead is not None else self.lookahead(pre)
        loss_incentive = self.incentive_loss(post, la)
        loss_cost = self.cost_loss(la, pre)
        out = {"loss_actor": -la.objective.sum(), "loss_incentive": loss_incentive, "loss_cost": loss_cost}
        for name, layout in (("pre", pre_layout), ("post", post_layout)):
            if layout is not None:  # a batch laid out one episode per row: what it used, what it left out
                out[f"{name}_episodes"] = torch.tensor(layout.episodes)
                out[f"{name}_frames_dropped"] = torch.tensor(layout.frames_dropped)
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
