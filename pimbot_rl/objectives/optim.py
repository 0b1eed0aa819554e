"""Adam with one learning rate per row of the seed dim (packed hyperparameter sweeps).

A packed trainer trains several condition groups in one batch; in a hyperparameter sweep the
groups differ in their learning rates. Every parameter of pimbot_rl's batched networks has the
seed (row) dim first, so :class:`RowAdam` is Adam with ``lr`` a ``[P]`` tensor broadcast over
each parameter's other dims. Its state (``step``, ``exp_avg``, ``exp_avg_sq`` per parameter) and
``state_dict`` layout are those of :class:`torch.optim.Adam`, so a job's rows of it are a
checkpoint the job can resume alone.

It is plain Adam (no weight decay, no AMSGrad), written in the arithmetic of torch's fused CPU
kernel (``exp_avg.lerp_``, one fused multiply-add for ``exp_avg_sq``, a correctly rounded √,
the step size and the bias corrections in double precision, then rounded): row ``r`` of a parameter steps as
``torch.optim.Adam(..., lr=lr[r], fused=True)`` steps it, bit for bit in the kernel's vectorised
body (tested on this CPU); the few elements past its last full vector, and other kernels, may
differ in the last ulp, the standard to which rows of different batch sizes agree.

Examples:
    >>> import torch
    >>> w = torch.nn.Parameter(torch.zeros(3, 2))
    >>> opt = RowAdam([w], lr=torch.tensor([1e-3, 1e-2, 1e-1]))
    >>> w.grad = torch.ones(3, 2)
    >>> opt.step()
    >>> [round(v, 4) for v in (-w[:, 0]).tolist()]  # Adam's first step moves each row by its lr
    [0.001, 0.01, 0.1]
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch


class RowAdam(torch.optim.Optimizer):
    """Adam whose learning rate is a ``[P]`` tensor: row ``r`` of every parameter steps with ``lr[r]``.

    Args:
        params: parameters whose first dim is the seed (row) dim, all of the same size ``P``.
        lr: a float (every row) or a ``[P]`` tensor of learning rates >= 0.
        betas: Adam's (β₁, β₂).
        eps: Adam's ε (added to √v̂; the updater may change ``param_groups[0]["eps"]`` per step).

    Examples:
        >>> import torch
        >>> w = torch.nn.Parameter(torch.ones(2, 4))
        >>> opt = RowAdam([w], lr=torch.tensor([0.0, 0.5]))
        >>> w.grad = torch.ones(2, 4); opt.step()
        >>> w[0].tolist() == [1.0] * 4, bool((w[1] < 1).all())
        (True, True)
    """

    def __init__(
        self,
        params: Iterable[torch.Tensor],
        lr: float | torch.Tensor = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        params = list(params)
        if not params:
            raise ValueError("RowAdam needs at least one parameter")
        rows = {p.shape[0] if p.dim() else None for p in params}
        if len(rows) != 1 or None in rows:
            raise ValueError(
                f"every parameter must have the same leading row dim, got sizes {sorted(map(str, rows))}"
            )
        (n_rows,) = rows
        # (float64: a row's step size is lr / (1 - β₁ᵗ) in double, as torch's kernels compute it)
        lr_t = torch.as_tensor(lr, dtype=torch.float64, device=params[0].device).detach().clone()
        if lr_t.dim() == 0:
            lr_t = lr_t.expand(n_rows).clone()
        if lr_t.shape != (n_rows,):
            raise ValueError(f"lr must be a float or a [{n_rows}] tensor, got shape {tuple(lr_t.shape)}")
        if not bool(torch.isfinite(lr_t).all()) or bool((lr_t < 0).any()):
            raise ValueError(f"lr must be finite and >= 0, got {lr_t.tolist()}")
        b1, b2 = betas
        if not (0.0 <= b1 < 1.0 and 0.0 <= b2 < 1.0):
            raise ValueError(f"betas must be in [0, 1), got {betas}")
        if not (math.isfinite(eps) and eps >= 0):
            raise ValueError(f"eps must be a finite number >= 0, got {eps}")
        super().__init__(params, {"lr": lr_t, "betas": (float(b1), float(b2)), "eps": float(eps)})
        self.n_rows = n_rows

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        """One Adam step of every parameter that has a gradient."""
        if closure is not None:
            raise ValueError("RowAdam does not take a closure")
        for group in self.param_groups:
            lr: torch.Tensor = group["lr"]
            b1, b2 = group["betas"]
            eps = float(group["eps"])
            for p in group["params"]:
                g = p.grad
                if g is None:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = torch.tensor(0.0)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["step"] += 1
                t = float(state["step"])
                m, v = state["exp_avg"], state["exp_avg_sq"]
                m.lerp_(g, 1 - b1)
                # v·β₂ + ((1-β₂)·g)·g as one multiply-add, the kernel's order
                torch.addcmul(v.mul_(b2), g * (1 - b2), g, out=v)
                # a tensor divisor: torch multiplies by the reciprocal of a scalar one, the kernel divides
                bc2_sqrt = torch.full((1,), math.sqrt(1 - b2**t), dtype=p.dtype, device=p.device)
                # √v correctly rounded, as the kernel's vector sqrt (torch.sqrt may be off by an ulp)
                denom = (v.double().sqrt_().to(p.dtype) / bc2_sqrt).add_(eps)
                neg_step = (-(lr / (1 - b1**t))).to(p.dtype).view(-1, *([1] * (p.dim() - 1)))
                p.add_((neg_step * m) / denom)
        return None

    def load_state_dict(self, state_dict) -> None:  # type: ignore[override]
        """Load an Adam state (this optimiser's, or a ``torch.optim.Adam``'s of the same parameters).

        The per-row learning rates stay this optimiser's own.
        """
        lrs = [g["lr"] for g in self.param_groups]
        super().load_state_dict(state_dict)
        for g, lr in zip(self.param_groups, lrs):
            g["lr"] = lr
