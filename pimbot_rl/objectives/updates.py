"""Step 4 of LIO: the incentive (and cost-of-giving) optimisers, per-giver or coupled.

:class:`IncentiveUpdater` owns the Adam optimisers of η and applies one of the two incentive
update rules of docs/SCIENCE.md §3 after :class:`~pimbot_rl.objectives.LIOLoss` has built τ
and τ̂:

``"own"`` (the paper's description)
    one Adam on Σ_i loss_i, where giver i's gradient comes from its own loss only (the loss
    makes sure of that), and a second Adam on the cost of giving.
``"coupled"`` (the reference code)
    agent after agent, in index order: giver i's Adam steps *every* η and the recipients' θ on
    loss_i, rebuilt at the parameters the previous givers left, and giver i's cost Adam steps
    η_i on its cost. Each agent owns its two optimisers, so each keeps its own moment slots
    for every tensor. The θ moved here is a working copy: θ ← θ̂ (step 5) overwrites it, as in
    the reference, but the moves change the later givers' losses and the Adam state persists.

Both compute the incentive and the cost gradient at the same η before stepping (the
reference runs them in one racy ``sess.run``; this is its deterministic version).

``adam_eps_style="tf"`` reproduces TensorFlow 1's Adam, which adds ε to √v̂ *before* the
bias correction of the step size: torch's Adam with ε_t = ε / √(1 − β₂ᵗ) at step t.

The learning rates are floats (torch's fused Adam, as always), or one per row of the seed dim
(a packed sweep over them, :mod:`pimbot_rl.modules.rows`): each optimiser is then a
:class:`~pimbot_rl.objectives.optim.RowAdam`, whose state has torch Adam's layout, and
:meth:`IncentiveUpdater.state_dict` gives any block of rows the state an updater of those rows
alone would hold.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from pimbot_rl.modules import rows as R
from pimbot_rl.objectives.lio import LIOLoss
from pimbot_rl.objectives.lookahead import Lookahead
from pimbot_rl.objectives.optim import RowAdam

ADAM_EPS_STYLES = ("torch", "tf")


class IncentiveUpdater:
    """The η optimisers of a :class:`~pimbot_rl.objectives.LIOLoss` and its update rule.

    Args:
        loss: the LIO loss; its ``incentive_update`` (``"own"`` or ``"coupled"``) picks the rule.

    Keyword Args:
        lr_incentive: Adam learning rate of the incentive objective (LIO: 1e-3).
        lr_cost: Adam learning rate of the cost of giving (LIO: 1e-4; ignored when the loss
            has ``cost_coeff == 0`` in every row). Either rate is a number, or a tensor of the
            networks' ``param_shape`` ``[n_rows]``, one rate per row (then a
            :class:`~pimbot_rl.objectives.optim.RowAdam` steps the rows).
        adam_eps_style: ``"torch"`` (default) or ``"tf"`` (TensorFlow 1's ε placement).
        eps: Adam's ε (1e-8 in both frameworks).
        fused: use torch's fused Adam kernel (default: on CPU and CUDA).
        shortcut_two_agents: with N = 2 run the coupled rule through the (identical, cheaper)
            own path; ``False`` forces the sequential implementation (the tests compare both).

    Examples:
        One LIO iteration of the reference learner in ER(3, 2):

        >>> import torch
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
        >>> env, pol, inc = EscapeRoomEnv(3, 2, batch_size=(4,)), PolicyNet(11, 3, 3), IncentiveNet(11, 3, 3)
        >>> updater = IncentiveUpdater(
        ...     LIOLoss(pol, inc, lookahead_lr=1e-2, incentive_update="coupled"),
        ...     lr_incentive=1e-3, lr_cost=1e-4, adam_eps_style="tf",
        ... )
        >>> @torch.no_grad()  # rollouts are data: no graph to η through what was sent
        ... def rollout(policy):
        ...     return env.rollout(5, make_lio_policy(policy, inc), break_when_any_done=False)
        >>> tau = rollout(pol)
        >>> la = updater.loss.lookahead(tau, differentiable=updater.needs_differentiable_lookahead)
        >>> eta0 = [p.detach().clone() for p in inc.parameter_list()]
        >>> out = updater.step(tau, rollout(updater.loss.acting_policy(la)), la)
        >>> updater.loss.apply_update(la)
        >>> sorted(out), any(bool((p != q).any()) for p, q in zip(inc.parameter_list(), eta0))
        (['loss_cost', 'loss_incentive'], True)
    """

    def __init__(
        self,
        loss: LIOLoss,
        *,
        lr_incentive: R.RowValue,
        lr_cost: R.RowValue,
        adam_eps_style: str = "torch",
        eps: float = 1e-8,
        fused: bool | None = None,
        shortcut_two_agents: bool = True,
    ) -> None:
        if adam_eps_style not in ADAM_EPS_STYLES:
            raise ValueError(f"adam_eps_style must be 'torch' or 'tf', got {adam_eps_style!r}")
        shape = tuple(loss.policy_net.param_shape)
        for name, v in (("lr_incentive", lr_incentive), ("lr_cost", lr_cost), ("eps", eps)):
            if isinstance(v, torch.Tensor) and name != "eps":
                R.check_rows(name, v, shape)
                if len(shape) != 1:
                    raise ValueError(f"{name}: one rate per row needs a single seed dim, got {list(shape)}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if R.is_rows(lr_incentive):
            lr_incentive = R.row_value(lr_incentive)
        if R.is_rows(lr_cost):
            lr_cost = R.row_value(lr_cost)
        self.loss = loss
        self.mode = loss.incentive_update
        #: the rule actually run: with two agents loss_i depends on η_i alone and the coupled
        #: steps are the per-giver ones (tested to 1e-10), so the cheaper own path runs them
        self.rule = "own" if loss.n_agents == 2 and shortcut_two_agents else self.mode
        self.adam_eps_style = adam_eps_style
        self.eps = float(eps)
        eta = loss.incentive_net.parameter_list()
        if fused is None:
            fused = eta[0].device.type in ("cpu", "cuda")
        has_cost = R.any_positive(loss.cost_coeff)
        #: the param group of a torch Adam of these settings (the layout of a state of rows alone)
        self._adam_group = {
            k: v
            for k, v in torch.optim.Adam([eta[0]], lr=1.0, eps=self.eps, fused=fused).param_groups[0].items()
            if k != "params"
        }

        def adam(params: Sequence[torch.Tensor], lr: R.RowValue) -> torch.optim.Optimizer:
            if R.is_rows(lr):
                return RowAdam(list(params), lr=lr, eps=self.eps)
            return torch.optim.Adam(list(params), lr=lr, eps=self.eps, fused=fused)

        if self.rule == "own":
            self.opt_incentive = [adam(eta, lr_incentive)]
            self.opt_cost = [adam(eta, lr_cost)] if has_cost else []
            self.policy_work: list[torch.Tensor] = []
        else:
            # the recipients' θ as the givers' optimisers move it (reset to θ every iteration)
            self.policy_work = [
                torch.nn.Parameter(p.detach().clone()) for p in loss.policy_net.parameter_list()
            ]
            n = loss.n_agents
            self.opt_incentive = [adam([*eta, *self.policy_work], lr_incentive) for _ in range(n)]
            self.opt_cost = [adam(eta, lr_cost) for _ in range(n)] if has_cost else []

    @property
    def needs_differentiable_lookahead(self) -> bool:
        """Whether :meth:`step` needs ``loss.lookahead(tau)`` with its graph (the own rule)."""
        return self.rule == "own"

    # ------------------------------------------------------------------ steps
    def _step(self, opt: torch.optim.Optimizer, grads: Sequence[torch.Tensor]) -> None:
        params = opt.param_groups[0]["params"]
        for p, g in zip(params, grads):
            p.grad = g
        if self.adam_eps_style == "tf":
            state = opt.state.get(params[0])
            t = 1 + (int(state["step"]) if state else 0)
            beta2 = opt.param_groups[0]["betas"][1]
            opt.param_groups[0]["eps"] = self.eps / math.sqrt(1.0 - beta2**t)
        opt.step()
        for p in params:
            p.grad = None

    def step(
        self, tau: TensorDictBase, tau_hat: TensorDictBase, lookahead: Lookahead
    ) -> dict[str, torch.Tensor]:
        """Step η on the LIO losses of τ (collected with θ) and τ̂ (collected with θ̂).

        ``lookahead`` is :meth:`LIOLoss.lookahead` on τ (``differentiable=False`` is enough for
        the coupled rule, which rebuilds each giver's graph). Returns the (detached) incentive
        and cost losses summed over givers and seeds; in coupled mode each giver's value is
        taken at the parameters its update started from.
        """
        eta = self.loss.incentive_net.parameter_list()
        if self.rule == "own":
            out = self.loss(TensorDict(pre=tau, post=tau_hat, batch_size=[]), lookahead=lookahead)
            cost = out["loss_cost"]
            g_inc = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=bool(self.opt_cost))
            g_cost = torch.autograd.grad(cost, eta) if self.opt_cost else None
            self._step(self.opt_incentive[0], g_inc)
            if g_cost is not None:
                self._step(self.opt_cost[0], g_cost)
            return {"loss_incentive": out["loss_incentive"].detach(), "loss_cost": cost.detach()}
        with torch.no_grad():
            for w, p in zip(self.policy_work, self.loss.policy_net.parameter_list()):
                w.copy_(p)
        data = TensorDict(pre=tau, post=tau_hat, batch_size=[])
        total_inc, total_cost = 0.0, 0.0
        for i in range(self.loss.n_agents):
            loss_i, cost_i = self.loss.giver_losses(data, i, self.policy_work)
            g_inc = torch.autograd.grad(loss_i, [*eta, *self.policy_work], retain_graph=bool(self.opt_cost))
            if self.opt_cost:
                g_cost = torch.autograd.grad(cost_i, eta)
            self._step(self.opt_incentive[i], g_inc)
            if self.opt_cost:
                self._step(self.opt_cost[i], g_cost)
            total_inc = total_inc + loss_i.detach()
            total_cost = total_cost + cost_i.detach()
        return {"loss_incentive": total_inc, "loss_cost": total_cost}

    # --------------------------------------------------------------- state
    def optimizers(self) -> list[tuple[str, torch.optim.Optimizer]]:
        """``(name, optimizer)`` of every optimiser (for finiteness checks and checkpoints)."""
        out = [(f"incentive optimiser {i}", o) for i, o in enumerate(self.opt_incentive)]
        out += [(f"cost optimiser {i}", o) for i, o in enumerate(self.opt_cost)]
        return out

    def state_dict(self, rows: slice | None = None, *, cost: bool = True) -> dict[str, Any]:
        """Optimiser states.

        In ``own`` mode the layout of earlier checkpoints (``opt_incentive`` / ``opt_cost`` single
        states) is kept.

        With ``rows`` (a block of the seed dim), the state an updater of those rows alone holds:
        every tensor with the seed dim cut to the rows (the scalar ``step`` counts kept), and a
        :class:`~pimbot_rl.objectives.optim.RowAdam`'s group in torch Adam's layout, with the
        rows' learning rate as a float when they share one (the rows of one packed job always
        do). ``cost=False`` leaves out the cost optimisers: rows whose ``cost_coeff`` is 0
        have none alone (their rows of a shared one never move).
        """
        inc = [self._state(o, rows) for o in self.opt_incentive]
        costs = [self._state(o, rows) for o in self.opt_cost] if cost else []
        if self.rule == "own":
            return {"opt_incentive": inc[0], "opt_cost": costs[0] if costs else None}
        return {"opt_incentive": inc, "opt_cost": costs}

    def _state(self, opt: torch.optim.Optimizer, rows: slice | None) -> dict[str, Any]:
        state = opt.state_dict()
        if rows is None:
            return state
        cut = {i: {k: _cut(v, rows) for k, v in s.items()} for i, s in state["state"].items()}
        groups = []
        for g in state["param_groups"]:
            if isinstance(opt, RowAdam):
                lr = g["lr"][rows]
                lr = float(lr[0]) if bool((lr == lr[0]).all()) else lr.clone()
                g = {
                    **self._adam_group,
                    "lr": lr,
                    "betas": g["betas"],
                    "eps": g["eps"],
                    "params": g["params"],
                }
            groups.append(dict(g))
        return {"state": cut, "param_groups": groups}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Load the states :meth:`state_dict` saved; a wrong number of states raises ``ValueError``."""
        inc, cost = state["opt_incentive"], state["opt_cost"]
        if self.rule == "own":
            inc, cost = [inc], ([] if cost is None else [cost])
        if not isinstance(inc, list) or len(inc) != len(self.opt_incentive):
            raise ValueError(
                f"expected {len(self.opt_incentive)} incentive optimiser states ({self.mode} update)"
            )
        if not isinstance(cost, list) or len(cost) != len(self.opt_cost):
            raise ValueError(f"expected {len(self.opt_cost)} cost optimiser states ({self.mode} update)")
        for o, s in zip([*self.opt_incentive, *self.opt_cost], [*inc, *cost]):
            o.load_state_dict(s)


def _cut(value: Any, rows: slice) -> Any:
    """An optimiser state entry of the rows ``rows`` (a tensor without the seed dim is kept whole)."""
    if not isinstance(value, torch.Tensor):
        return value
    return value[rows].clone() if value.dim() >= 1 else value.clone()
