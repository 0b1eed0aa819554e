"""The differentiable one-step policy lookahead of LIO, as tensor functions (docs/SCIENCE.md §3.3-3.8).

Every recipient takes one policy-gradient step ``θ̂ = θ + β ∇θ J(θ, η)`` (:func:`policy_step`);
the givers' incentive loss is then differentiated *through* θ̂. There are two ways to do that,
both exact (docs/SCIENCE.md §3.6):

* ``create_graph``: :func:`policy_step` with ``create_graph=True`` keeps θ̂ a differentiable
  function of η, and the incentive loss back-propagates through it (double backward);
* ``first_order``: θ̂ is a plain value, and :func:`first_order_incentive_loss` gives the same
  η-gradient from per-sample gradient kernels between τ at θ and τ̂ at θ̂.

:func:`giver_copies` builds the per-giver copies of the incentive matrix that make each giver's
gradient come from its own loss only (docs/SCIENCE.md §3.8). Nothing here reads a tensordict or
holds a network; :class:`~pimbot_rl.objectives.LIOLoss` composes these functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from pimbot_rl.modules import rows as R
from pimbot_rl.objectives import functional as F

LOOKAHEAD_MODES = ("create_graph", "first_order")
"""How the incentive gradient goes through θ̂ (``LIOLoss(lookahead_mode=...)``)."""


class Lookahead(NamedTuple):
    """The inner step of one LIO iteration (returned by :meth:`~pimbot_rl.objectives.LIOLoss.lookahead`)."""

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


def policy_step(
    objective: torch.Tensor,
    params: Sequence[torch.Tensor],
    lr: R.RowValue,
    *,
    create_graph: bool = False,
    lead: int = 0,
) -> list[torch.Tensor]:
    """One gradient-ascent step ``θ + lr · ∇θ Σ objective`` of every parameter tensor.

    With ``create_graph=True`` the result keeps its graph to whatever ``objective`` depends on
    (η through the learning reward): the second-order path. Otherwise it is detached. The graph
    of ``objective`` is kept either way (the caller may still differentiate it). ``lr`` is a
    float or one step size per row, whose dims start at dim ``lead`` of every parameter
    (after the giver copies, :mod:`pimbot_rl.modules.rows`).

    Examples:
        >>> theta = torch.tensor([1.0, 2.0], requires_grad=True)
        >>> policy_step(-(theta**2), [theta], 0.25)[0].tolist()  # θ - 0.25 · 2θ
        [0.5, 1.0]
    """
    grads = torch.autograd.grad(objective.sum(), params, retain_graph=True, create_graph=create_graph)
    stepped = F.sgd_step(params, grads, lr, lead=lead)
    return stepped if create_graph else [t.detach() for t in stepped]


def giver_copies(incentive: torch.Tensor, separate: bool) -> torch.Tensor:
    """``[*B, T, N, N]`` incentives -> ``[G, *B, T, N, N]``, one matrix per copy of θ̂.

    With ``separate``, ``G = N`` and in copy ``i`` only giver ``i``'s row keeps its graph to η
    (the other givers' incentives are constants), so ``∇η_i`` of copy ``i``'s loss is giver
    ``i``'s own; otherwise ``G = 1``, the matrix itself.
    """
    if not separate:
        return incentive.unsqueeze(0)
    g = incentive.shape[-2]
    det = incentive.detach()
    own = (incentive - det).movedim(-2, 0)  # [G=i, *B, T, N(j)]
    rows = torch.eye(g, dtype=incentive.dtype, device=incentive.device)
    rows = rows.view(g, *([1] * (incentive.dim() - 2)), g, 1)
    return det.unsqueeze(0) + rows * own.unsqueeze(-2)


def first_order_incentive_loss(
    value: torch.Tensor,
    kernel: torch.Tensor,
    outer_returns: torch.Tensor,
    learning_returns: torch.Tensor,
    valid: torch.Tensor,
    scale: torch.Tensor | None,
    lr: R.RowValue,
    n_param_dims: int,
) -> torch.Tensor:
    """Σ_i loss_i with the exact bilevel η-gradient, without a second-order graph (SCIENCE.md §3.6).

    Args:
        value: Σ_i loss_i (no graph needed), returned as the value.
        kernel: ``[P·N(j), R, R̂]`` per-agent gradient kernels ``K_j(t, t̂)`` between the samples
            of τ at θ and of τ̂ at θ̂ (:func:`~pimbot_rl.modules.lio.gradient_kernel`).
        outer_returns: ``[*P, *E, T̂, N(i)]`` every giver's extrinsic reward-to-go on τ̂, zero on
            invalid steps.
        learning_returns: ``[G, *P, *E, T, N(j)]`` the recipients' learning reward-to-go on τ,
            per copy, with graph to η.
        valid: ``[*P, *E, T]`` valid steps of τ.
        scale: ``[G, *P, *E, T, N]`` objective scale of the recipients, or ``None``.
        lr: β, the step size of the inner step (a float, or one per row: a tensor of the
            parameter batch shape, multiplying each row's term before the sum).
        n_param_dims: ``len(P)``.

    Returns ``value + (s - s.detach())`` with the surrogate ``s = β Σ_ij Σ_t D^ij_t G^j_t(η)``:
    ``D^ij_t = -Σ_t̂ K_j(t, t̂) Ĝ^i_t̂ / n_ep`` is the directional derivative of giver i's loss
    along recipient j's sample t (zero for i = j); the copies ``G`` (1 or N) pick which giver's
    ``D`` each copy of the learning reward meets.
    """
    p = n_param_dims
    g, n = learning_returns.shape[0], outer_returns.shape[-1]
    steps = learning_returns.shape[1:-1]  # [*P, *E, T] of τ
    with torch.no_grad():
        n_ep = F.n_episodes(outer_returns.shape, p, 1)
        weights = outer_returns.flatten(p, -2)  # [*P, R̂, N(i)]
        # [*P, N(j), R̂, N(i)]
        weights = weights.unsqueeze(p).expand(*weights.shape[:p], n, *weights.shape[p:])
        d = -torch.bmm(kernel, weights.reshape(-1, *weights.shape[-2:])) / n_ep  # [P·N(j), R, N(i)]
        d = d.view(*steps[:p], n, -1, n)  # [*P, N(j), R, N(i)]
        d = d * (~torch.eye(n, dtype=torch.bool, device=d.device)).to(d.dtype).unsqueeze(-2)  # c_i^i = 0
        # [*P, N(j), R, N(i)] -> per copy: [G, *P, R, N(j)]
        d = d.movedim(-1, 0) if g > 1 else d.sum(-1, keepdim=True).movedim(-1, 0)
        d = d.movedim(p + 1, -1).reshape(g, *steps, n)  # [G, *P, *E, T, N(j)]
    per_step = d * learning_returns * valid.unsqueeze(0).unsqueeze(-1)
    if scale is not None:
        per_step = per_step * scale
    if R.is_rows(lr):  # [G, *P, N] per row, then summed
        surrogate = R.scale_rows(lr, F.reduce_episodes(per_step, p + 1, 1), lead=1).sum()
    else:
        surrogate = lr * F.reduce_episodes(per_step, p + 1, 1).sum()
    return value + (surrogate - surrogate.detach())
