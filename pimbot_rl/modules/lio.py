"""The networks of a LIO agent: an exploration-mixed policy and an incentive function.

Both follow the LIO reference implementation (Yang et al., NeurIPS 2020; docs/SCIENCE.md §3):

* policy: MLP ``obs -> 64 -> 32 -> |A|`` (ReLU; IPD ``16 -> 8``), softmax, mixed with uniform
  noise *inside* the distribution, ``π_ε = (1 - ε)·π + ε/|A|``, so log-probabilities are exact;
* incentive function: MLP ``[obs_i, onehot(a_j) for j != i] -> 64 -> 16 -> N`` (ReLU, no bias
  on the output; IPD ``16 -> 8``), ``sigmoid × R_max``, the entry for the giver itself zeroed.
  It writes ``("agents", "incentive")`` ``[*B, N, N]`` with row = giver.

Parameters are independent per agent and per seed (:class:`~pimbot_rl.modules.mlp.AgentMLP`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import ProbabilisticActor

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.modules import rows as R
from pimbot_rl.modules.mlp import (
    AgentMLP,
    PreparedMLP,
    activation_derivative,
    agent_mlp,
    block_forward,
    block_weights,
    check_size,
    to_blocks,
)
from pimbot_rl.rng import sample_categorical
from pimbot_rl.transforms.act import ActPipeline


def keep_and_floor(
    epsilon: float | torch.Tensor, n_actions: int, dtype: torch.dtype
) -> tuple[float, float] | tuple[torch.Tensor, torch.Tensor]:
    """``(1 - ε, ε/|A|)`` of the ε-mixture.

    Floats for a number ε. For one ε per row (a tensor) they are computed in double and then
    rounded to ``dtype``: the arithmetic a float ε gets (:mod:`pimbot_rl.modules.rows`).

    Examples:
        >>> keep_and_floor(0.5, 4, torch.float32)
        (0.5, 0.125)
    """
    if isinstance(epsilon, torch.Tensor):
        e = epsilon.to(torch.float64)
        return (1.0 - e).to(dtype), (e / n_actions).to(dtype)
    return 1.0 - float(epsilon), float(epsilon) / n_actions


def mixture_probs(logits: torch.Tensor, epsilon: torch.Tensor | float) -> torch.Tensor:
    """``(1 - ε)·softmax(logits) + ε/|A|`` over the last dim."""
    n_actions = logits.shape[-1]
    return (1.0 - epsilon) * torch.softmax(logits, dim=-1) + epsilon / n_actions


class _AgentNet(nn.Module):
    """What the policy and the incentive network share: an :class:`AgentMLP` and its parameters."""

    mlp: AgentMLP

    @property
    def param_shape(self) -> tuple[int, ...]:
        return self.mlp.param_shape

    def parameter_list(self) -> list[torch.Tensor]:
        """The parameters in the fixed order ``functional`` expects (``[w0, b0, w1, ...]``)."""
        return [p for pair in zip(self.mlp.weights(), self.mlp.biases()) for p in pair if p is not None]


class PolicyNet(_AgentNet):
    """Per-agent policy producing exploration-mixed action probabilities.

    Args:
        obs_dim: observation size.
        n_actions: |A|.
        n_agents: N.
        hidden: hidden sizes (LIO: ``(64, 32)`` for Escape Room, ``(16, 8)`` for IPD).
        param_shape: parameter batch dims, ``(n_seeds,)`` for vectorised seeds.
        epsilon: initial ε of the mixture (a buffer; trainers update it every iteration with
            :meth:`set_epsilon`): a number, or a tensor of shape ``param_shape``, one ε per row.
        generators: one generator per seed for the initialisation.
        activation: hidden-layer activation (ReLU, as LIO), used by every forward.

    Examples:
        >>> import torch
        >>> net = PolicyNet(7, 3, 2, param_shape=(4,), epsilon=0.5)
        >>> p = net(torch.zeros(4, 2, 7))
        >>> p.shape, bool(torch.allclose(p.sum(-1), torch.ones(4, 2))), bool((p >= 0.5 / 3).all())
        (torch.Size([4, 2, 3]), True, True)
    """

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        n_agents: int,
        hidden: Sequence[int] = (64, 32),
        param_shape: Sequence[int] = (),
        epsilon: float = 0.0,
        generators: Sequence[torch.Generator] | None = None,
        *,
        activation=torch.relu,
    ) -> None:
        super().__init__()
        check_size("n_actions", n_actions)
        self.mlp = AgentMLP(
            obs_dim, hidden, n_actions, n_agents, param_shape, generators=generators, activation=activation
        )
        self.n_actions = int(n_actions)
        self.n_agents = int(n_agents)
        self.register_buffer("epsilon", self._epsilon_buffer(epsilon))

    def _epsilon_buffer(self, epsilon: float | torch.Tensor) -> torch.Tensor:
        """The ``epsilon`` buffer of a validated ε: 0-dim for a number, ``param_shape`` per row."""
        if isinstance(epsilon, torch.Tensor):
            return R.check_rows("epsilon", epsilon, self.param_shape, high=1.0).to(torch.float32)
        if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be a number in [0, 1], got {epsilon!r}")
        return torch.tensor(float(epsilon))

    @torch.no_grad()
    def set_epsilon(self, epsilon: float | torch.Tensor) -> None:
        """Set the mixture's ε: a number for every row, or a tensor of shape ``param_shape``.

        A number fills the 0-dim buffer in place, as trainers always did; a per-row tensor
        (a packed trainer whose jobs' ε schedules differ) replaces it by one ε per row.

        Examples:
            >>> import torch
            >>> net = PolicyNet(7, 3, 2, param_shape=(2,))
            >>> net.set_epsilon(torch.tensor([0.0, 1.0]))
            >>> bool(torch.allclose(net(torch.zeros(2, 2, 7))[1], torch.full((2, 3), 1 / 3)))
            True
        """
        if not isinstance(epsilon, torch.Tensor) and self.epsilon.dim() == 0:
            self.epsilon.fill_(epsilon)
            return
        self.epsilon = self._epsilon_buffer(epsilon).to(device=self.epsilon.device, dtype=self.epsilon.dtype)

    def _mixture(self, logits: torch.Tensor, eps, n_param_dims: int) -> torch.Tensor:
        """:func:`mixture_probs` of ``logits`` (``n_param_dims`` leading dims) with ε = ``eps``.

        A per-row ε (a tensor of shape ``param_shape``) meets each row's logits in their dtype.
        """
        if isinstance(eps, torch.Tensor) and eps.dim() > 0:
            eps = R.row_view(eps, logits.dim(), n_param_dims - len(self.param_shape), like=logits)
        return mixture_probs(logits, eps)

    def functional(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        epsilon: torch.Tensor | float | None = None,
        n_param_dims: int | None = None,
    ) -> torch.Tensor:
        """Probabilities under ``params`` (same order as :meth:`parameter_list`)."""
        weights, biases = self.mlp.split(params)
        n_param_dims = self.mlp.n_param_dims if n_param_dims is None else n_param_dims
        logits = agent_mlp(obs, weights, biases, n_param_dims, self.mlp.activation)
        return self._mixture(logits, self.epsilon if epsilon is None else epsilon, n_param_dims)

    def functional_log_probs(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        epsilon: float | torch.Tensor | None = None,
        n_param_dims: int | None = None,
    ) -> torch.Tensor:
        """``log π_ε`` under ``params``: with ε = 0 the stable ``log_softmax`` of the logits.

        ``log(softmax)`` is ``-inf`` once a probability underflows (a very peaked policy, e.g.
        under a fake incentive of 50 per step), where ``log_softmax`` stays finite; with ε > 0
        the mixture is at least ε/|A| and its log is taken directly.
        """
        eps = self.epsilon if epsilon is None else epsilon
        if isinstance(eps, (int, float)) and eps == 0:
            weights, biases = self.mlp.split(params)
            n_param_dims = self.mlp.n_param_dims if n_param_dims is None else n_param_dims
            logits = agent_mlp(obs, weights, biases, n_param_dims, self.mlp.activation)
            return torch.log_softmax(logits, dim=-1)
        return torch.log(self.functional(params, obs, eps, n_param_dims))

    @torch.no_grad()
    def log_prob_grad_features(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        action: torch.Tensor,
        epsilon: float | torch.Tensor | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-sample gradient factors of ``log π_ε(action | obs)`` with respect to ``params``.

        ``epsilon`` is the ε of the mixture (default: the module's current ε, one per row if
        the buffer holds one per row; ``0.0`` gives the plain softmax, as the reference's outer
        incentive loss uses).

        For every layer ``l`` the gradient of one sample's log-probability with respect to
        ``W_l`` is the outer product ``a_l ⊗ δ_l`` (input activation, back-propagated error)
        and with respect to ``b_l`` it is ``δ_l``. Returns ``[(A_l, Δ_l)]`` in the layout of
        every (parameter slice, agent) block: ``A_l`` ``[P·N, R, in_l (+1 for the bias)]`` and
        ``Δ_l`` ``[P·N, R, out_l]`` with ``R`` the samples (episode × time) of a block. The
        inner product of two samples' gradients is then ``Σ_l (a·a')(δ·δ')``, see
        :func:`gradient_kernel`.
        """
        weights, biases = self.mlp.split(params)
        p = self.mlp.n_param_dims
        param_shape = weights[0].shape[:p]
        if tuple(obs.shape[:p]) != tuple(param_shape):
            action = action.expand(*param_shape, *action.shape[p:])
        h, extra_shape = to_blocks(obs, param_shape)
        rows = math.prod(extra_shape)
        block_w, block_b = block_weights(weights, biases)
        trace: list[tuple[torch.Tensor, torch.Tensor]] = []
        h = block_forward(h, block_w, block_b, self.mlp.activation, trace)  # the one MLP forward
        acts, zs = [a for a, _ in trace], [z for _, z in trace]
        last = len(weights) - 1
        eps = self.epsilon if epsilon is None else epsilon
        soft = torch.softmax(h, dim=-1)
        a = action.movedim(-1, p).reshape(-1, rows, 1)
        s_a = torch.gather(soft, -1, a)
        # d log p_a / d logits = (1-ε)·s_a·(onehot(a) - s) / p_a
        # (with ε = 0 the factor is exactly 1, also where s_a underflows to 0)
        if isinstance(eps, torch.Tensor) and eps.dim() > 0:
            # one ε per (row, agent) block
            e = eps.to(device=s_a.device, dtype=torch.float64).reshape(-1).repeat_interleave(self.n_agents)
            e = e.view(-1, 1, 1)
            keep, floor = keep_and_floor(e, self.n_actions, s_a.dtype)
            p_a = keep * s_a + floor
            factor = torch.where(e == 0, 1.0, keep * s_a / p_a)
        else:
            keep, floor = keep_and_floor(eps, self.n_actions, s_a.dtype)
            p_a = keep * s_a + floor
            factor = 1.0 if float(eps) == 0 else keep * s_a / p_a
        delta = (torch.zeros_like(soft).scatter_(-1, a, 1.0) - soft) * factor
        feats: list[tuple[torch.Tensor, torch.Tensor]] = []
        for l in range(last, -1, -1):
            act = acts[l]
            if biases[l] is not None:
                act = torch.cat([act, torch.ones_like(act[..., :1])], dim=-1)
            feats.append((act, delta))
            if l > 0:
                grad_act = activation_derivative(self.mlp.activation, zs[l - 1], acts[l])
                delta = torch.bmm(delta, block_w[l].transpose(-1, -2)) * grad_act
        return feats[::-1]

    def prepared(self, params: Sequence[torch.Tensor] | None = None, epsilon: float | torch.Tensor = 0.0):
        """A fast no-grad ``obs -> probs`` callable for repeated evaluation (rollouts).

        With ``params=None`` it reads the module's own parameters through views, so it stays
        valid across in-place updates of them. ``epsilon``: a number, or one ε per row (a
        tensor of shape ``param_shape``).
        """
        mlp = _prepared(self, params)
        if isinstance(epsilon, torch.Tensor) and epsilon.dim() > 0:
            keep_rows, floor_rows = keep_and_floor(epsilon, self.n_actions, mlp.weights[0].dtype)

            def probs_rows(obs: torch.Tensor) -> torch.Tensor:
                out = torch.softmax(mlp(obs), dim=-1)
                keep, floor = (R.row_view(v, out.dim(), like=out) for v in (keep_rows, floor_rows))
                return out.mul_(keep).add_(floor)

            return probs_rows
        keep, floor = keep_and_floor(epsilon, self.n_actions, mlp.weights[0].dtype)

        def probs(obs: torch.Tensor) -> torch.Tensor:
            return torch.softmax(mlp(obs), dim=-1).mul_(keep).add_(floor)

        return probs

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Action probabilities ``π_ε`` ``[*P, *B, N, |A|]`` under the module's own parameters."""
        return self._mixture(self.mlp(obs), self.epsilon, self.mlp.n_param_dims)


_ONEHOT_INDEX: dict[tuple, torch.Tensor] = {}


def _prepared(module, params) -> PreparedMLP:
    """A :class:`PreparedMLP` of explicit ``params``, or a cached one viewing the module's own."""
    activation = module.mlp.activation
    if params is not None:
        return PreparedMLP(*module.mlp.split(params), module.mlp.n_param_dims, activation)
    own = module.parameter_list()
    cached = module.__dict__.get("_prepared_cache")
    if cached is None or any(a is not b for a, b in zip(cached[0], own)):
        with torch.inference_mode(False), torch.no_grad():
            detached = [p.detach() for p in own]
            cached = (own, PreparedMLP(*module.mlp.split(detached), module.mlp.n_param_dims, activation))
        module.__dict__["_prepared_cache"] = cached
    return cached[1]


def gradient_kernel(
    feats_a: Sequence[tuple[torch.Tensor, torch.Tensor]], feats_b: Sequence[tuple[torch.Tensor, torch.Tensor]]
) -> torch.Tensor:
    """``K[block, r, r'] = ∇θ log π(r) · ∇θ' log π'(r')`` from :meth:`PolicyNet.log_prob_grad_features`.

    Both feature sets must come from networks of the same architecture (e.g. θ on τ and θ̂ on
    τ̂); the result is ``[P·N, R_a, R_b]`` without ever forming a parameter-sized tensor.
    """
    k = None
    for (act_a, del_a), (act_b, del_b) in zip(feats_a, feats_b):
        term = torch.bmm(act_a, act_b.transpose(-1, -2)) * torch.bmm(del_a, del_b.transpose(-1, -2))
        k = term if k is None else k + term
    return k


def others_actions_onehot(action: torch.Tensor, n_actions: int, dtype=torch.float32) -> torch.Tensor:
    """``[*B, N] -> [*B, N, (N-1)·|A|]``: for agent i the one-hots of every j != i, in order."""
    n = action.shape[-1]
    key = (n, n_actions, str(action.device))
    idx = _ONEHOT_INDEX.get(key)
    if idx is None:
        with torch.inference_mode(False):  # an ordinary tensor, whatever mode first builds it
            others = rules.others_index(n, action.device)
            idx = (others.unsqueeze(-1) * n_actions + torch.arange(n_actions, device=action.device)).flatten(
                -2
            )
        _ONEHOT_INDEX[key] = idx
    onehot = torch.nn.functional.one_hot(action, n_actions).to(dtype).flatten(-2)
    return onehot[..., idx]


class IncentiveNet(_AgentNet):
    """Per-agent LIO incentive function ``r_η``; row i of the output is what agent i gives.

    Args:
        obs_dim: observation size.
        n_actions: |A| (the other agents' actions are one-hot encoded).
        n_agents: N.
        hidden: hidden sizes (LIO: ``(64, 16)`` for Escape Room, ``(16, 8)`` for IPD).
        r_max: incentives lie in ``[0, r_max]`` (LIO: 2 in Escape Room, 3 in IPD): a number, or
            a tensor of shape ``param_shape``, one ``r_max`` per row (a packed sweep over it).
        param_shape: parameter batch dims, ``(n_seeds,)`` for vectorised seeds.
        generators: one generator per seed for the initialisation.
        activation: hidden-layer activation (ReLU, as LIO), used by every forward.

    Examples:
        >>> import torch
        >>> net = IncentiveNet(7, 3, 2, r_max=2.0)
        >>> inc = net(torch.zeros(2, 7), torch.tensor([0, 2]))
        >>> inc.shape, inc.diagonal().tolist(), bool((inc <= 2.0).all())
        (torch.Size([2, 2]), [0.0, 0.0], True)
    """

    def __init__(
        self,
        obs_dim: int,
        n_actions: int,
        n_agents: int,
        hidden: Sequence[int] = (64, 16),
        r_max: float | torch.Tensor = 2.0,
        param_shape: Sequence[int] = (),
        generators: Sequence[torch.Generator] | None = None,
        *,
        activation=torch.relu,
    ) -> None:
        super().__init__()
        if isinstance(r_max, torch.Tensor):
            r_max = R.check_rows("r_max", r_max, tuple(param_shape), low_open=True)
        elif (
            isinstance(r_max, bool)
            or not isinstance(r_max, (int, float))
            or not math.isfinite(r_max)
            or not r_max > 0
        ):
            raise ValueError(f"r_max must be a finite number > 0, got {r_max!r}")
        for name, v in (("obs_dim", obs_dim), ("n_actions", n_actions), ("n_agents", n_agents)):
            check_size(name, v)
        in_dim = obs_dim + (n_agents - 1) * n_actions
        self.mlp = AgentMLP(
            in_dim,
            hidden,
            n_agents,
            n_agents,
            param_shape,
            out_bias=False,
            generators=generators,
            activation=activation,
        )
        self.n_actions = int(n_actions)
        self.n_agents = int(n_agents)
        # one per row: a float64 buffer (it follows .to(device)); else the float, as always
        rows = isinstance(r_max, torch.Tensor)
        self._r_max = None if rows else float(r_max)
        self.register_buffer("_r_max_rows", r_max if rows else None, persistent=False)
        self.register_buffer("_offdiag", (~torch.eye(n_agents, dtype=torch.bool)).float(), persistent=False)

    @property
    def r_max(self) -> float | torch.Tensor:
        """Incentives lie in ``[0, r_max]``: a float, or a ``float64`` tensor of one per row."""
        return self._r_max if self._r_max is not None else self._r_max_rows

    def _scale(self, out: torch.Tensor, n_param_dims: int) -> torch.Tensor:
        """``r_max`` times the off-diagonal mask, in ``out``'s dtype, to multiply the sigmoid ``out`` by."""
        if isinstance(self.r_max, torch.Tensor):  # per row: (r_max · 1) in double, then rounded
            r = R.row_view(self.r_max, out.dim(), n_param_dims - len(self.param_shape))
            return (r * self._offdiag).to(out.dtype)
        return (self.r_max * self._offdiag).to(out.dtype)

    def functional(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        action: torch.Tensor,
        n_param_dims: int | None = None,
    ) -> torch.Tensor:
        """Incentives ``[*B, N, N]`` under ``params`` (order of :meth:`parameter_list`)."""
        weights, biases = self.mlp.split(params)
        x = torch.cat([obs, others_actions_onehot(action, self.n_actions, obs.dtype)], dim=-1)
        n_param_dims = self.mlp.n_param_dims if n_param_dims is None else n_param_dims
        out = agent_mlp(x, weights, biases, n_param_dims, self.mlp.activation)
        return torch.sigmoid(out) * self._scale(out, n_param_dims)

    def prepared(self, params: Sequence[torch.Tensor] | None = None):
        """A fast no-grad ``(obs, action) -> incentive`` callable for rollouts."""
        mlp = _prepared(self, params)
        n_actions = self.n_actions
        if isinstance(self.r_max, torch.Tensor):
            if params is not None and tuple(mlp.param_shape) != tuple(self.param_shape):
                raise ValueError(
                    f"an incentive network with one r_max per row needs all its rows {list(self.param_shape)}, "
                    f"got parameters of rows {list(mlp.param_shape)}"
                )
            p = len(self.param_shape)

            def incentive_rows(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
                x = torch.cat([obs, others_actions_onehot(action, n_actions, obs.dtype)], dim=-1)
                out = mlp(x)
                return torch.sigmoid_(out).mul_(self._scale(out, p))

            return incentive_rows
        scale = self.r_max * self._offdiag

        def incentive(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            x = torch.cat([obs, others_actions_onehot(action, n_actions, obs.dtype)], dim=-1)
            return torch.sigmoid_(mlp(x)).mul_(scale)

        return incentive

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Incentives ``[*B, N, N]`` under the module's own parameters (see :meth:`functional`)."""
        return self.functional(self.parameter_list(), obs, action)


def make_actor(policy: PolicyNet, *, return_log_prob: bool = True) -> ProbabilisticActor:
    """Wrap a :class:`PolicyNet` as a TorchRL actor writing ``("agents", "action")``.

    Samples (``ExplorationType.RANDOM``) by default — TorchRL's own default would take the mode.

    Examples:
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> env = EscapeRoomEnv(2, 1, batch_size=(3,))
        >>> actor = make_actor(PolicyNet(7, 3, 2, epsilon=0.1))
        >>> td = env.rollout(5, actor, break_when_any_done=False)
        >>> td["agents", "action"].shape
        torch.Size([3, 5, 2])
    """
    module = TensorDictModule(policy, in_keys=[keys.OBSERVATION], out_keys=[keys.PROBS])
    return ProbabilisticActor(
        module,
        in_keys={"probs": keys.PROBS},
        out_keys=[keys.ACTION],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=return_log_prob,
        default_interaction_type=ExplorationType.RANDOM,
    )


def make_incentive_module(incentive: IncentiveNet) -> TensorDictModule:
    """Wrap an :class:`IncentiveNet` reading observation + joint action, writing the incentive."""
    return TensorDictModule(incentive, in_keys=[keys.OBSERVATION, keys.ACTION], out_keys=[keys.INCENTIVE])


class LIOActor(TensorDictModuleBase):
    """The act step of a LIO team as a TorchRL policy, manipulations included.

    Runs :class:`~pimbot_rl.transforms.act.ActPipeline` — the one act step the trainer,
    evaluation and videos use: sample every move from ``π_ε`` → move manipulations →
    incentives on the *executed* joint action → gift manipulations — and writes what was
    executed, so ``env.rollout(T, actor)`` records exactly what the env stepped on:

    * ``("agents", "action")``: the executed joint action;
    * ``("agents", "incentive")``: the incentives sent (only with an incentive network or
      a gift manipulation);
    * ``("agents", "intended_action")``: the sampled moves, when a move manipulation is given.

    Moves are sampled by inverse CDF from ``uniform(shape)`` (default ``torch.rand`` with
    ``generator``), the sampler of the trainer's rollouts; under
    ``set_exploration_type(DETERMINISTIC | MODE)`` the most likely move is taken. Acting
    carries no gradient (the losses recompute what they differentiate).

    Args:
        policy: the team's :class:`PolicyNet` (its ``epsilon`` buffer is the ε used).
        incentive: the team's :class:`IncentiveNet`, or ``None`` (nobody gives).

    Keyword Args:
        act_transforms: act-time manipulations, in order.
        uniform: ``shape -> uniforms in [0, 1)`` for the sampler (scripted randomness in tests).
        generator: generator of the default sampler.
        env: a pimbot_rl env the manipulations learn the game from (e.g. the stay action).

    Examples:
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> from pimbot_rl.transforms import BypassPolicy, FakeIncentive
        >>> env = EscapeRoomEnv(2, 1, batch_size=(3,))
        >>> actor = LIOActor(PolicyNet(7, 3, 2, epsilon=1.0), IncentiveNet(7, 3, 2),
        ...                  act_transforms=[BypassPolicy(0), FakeIncentive(0, value=9.0)], env=env)
        >>> td = env.rollout(5, actor, break_when_any_done=False)
        >>> td["agents", "action"][..., 0].unique().tolist(), td["agents", "incentive"][..., 0, 1].unique().tolist()
        ([1], [9.0])
    """

    def __init__(
        self,
        policy: PolicyNet,
        incentive: IncentiveNet | None = None,
        *,
        act_transforms: Sequence = (),
        uniform=None,
        generator: torch.Generator | None = None,
        env=None,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.incentive = incentive
        self.act = ActPipeline(act_transforms)
        core = getattr(env, "core", None)
        if core is not None:
            for t in self.act.transforms:
                t.bind(stay_action=core.stay_action, n_actions=core.n_actions)
        self.uniform = uniform
        self.generator = generator
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION]
        if incentive is not None or self.act.gift:
            self.out_keys.append(keys.INCENTIVE)
        if self.act.move:
            self.out_keys.append(keys.INTENDED_ACTION)

    def _sample(self, probs: torch.Tensor) -> torch.Tensor:
        if exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE):
            return probs.argmax(-1)
        shape = probs.shape[:-1]
        if self.uniform is not None:
            u = self.uniform(shape)
        else:
            u = torch.rand(shape, generator=self.generator, device=probs.device)
        return sample_categorical(probs, u)

    @torch.no_grad()
    def forward(self, tensordict):
        """Act on ``tensordict``'s observation; writes the :attr:`out_keys` in place and returns it."""
        obs = tensordict.get(keys.OBSERVATION)
        eps = self.policy.epsilon
        probs_fn = self.policy.prepared(None, eps if eps.dim() > 0 else float(eps))
        give = self.incentive.prepared() if self.incentive is not None else None
        step = self.act(obs, lambda o: self._sample(probs_fn(o)), give)
        tensordict.set(keys.ACTION, step.action)
        if keys.INCENTIVE in self.out_keys:
            tensordict.set(keys.INCENTIVE, step.incentive)
        if keys.INTENDED_ACTION in self.out_keys:
            tensordict.set(keys.INTENDED_ACTION, step.action if step.intended is None else step.intended)
        return tensordict


def make_lio_policy(
    policy: PolicyNet,
    incentive: IncentiveNet | None,
    act_transforms: Sequence = (),
    **kwargs,
) -> LIOActor:
    """The act-time LIO pipeline for ``env.rollout``: an :class:`LIOActor`.

    Sample the move, apply the move manipulations, compute the incentives on the executed
    joint action, apply the gift manipulations; the rollout records what was executed.
    Keyword arguments go to :class:`LIOActor` (``uniform``, ``generator``, ``env``).

    Examples:
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> env = EscapeRoomEnv(2, 1, batch_size=(3,))
        >>> pol = make_lio_policy(PolicyNet(7, 3, 2), IncentiveNet(7, 3, 2))
        >>> td = env.rollout(5, pol, break_when_any_done=False)
        >>> td["agents", "incentive"].shape
        torch.Size([3, 5, 2, 2])
    """
    return LIOActor(policy, incentive, act_transforms=act_transforms, **kwargs)
