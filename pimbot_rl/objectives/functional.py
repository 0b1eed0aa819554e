"""Pure functions behind the pimbot_rl objectives (no modules, no tensordicts).

Conventions: trajectories are ``[*B, T, ...]`` with time as the last batch dim (TorchRL's
rollout layout); per-agent quantities add an agent dim, e.g. rewards ``[*B, T, N]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from pimbot_rl.modules import rows as R


def valid_mask(done: torch.Tensor) -> torch.Tensor:
    """``[*B, T, 1]`` done flags -> ``[*B, T]`` bool: the steps of the first episode.

    A step is valid if no earlier step of the row ended an episode (the step that ends it is
    valid). Rows of a rollout that auto-reset after a done therefore count only their first
    episode, which is how LIO's buffers are built.
    """
    d = done.squeeze(-1).to(torch.int64)
    before = torch.cumsum(d, dim=-1) - d
    return before == 0


_DISCOUNT_CACHE: dict[tuple, torch.Tensor] = {}


def discount_matrix(
    n_steps: int, gamma: float, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """``[T, T]`` with ``D[t, t'] = γ^(t'-t)`` for ``t' >= t`` and 0 otherwise (cached)."""
    key = (n_steps, float(gamma), dtype, str(device))
    mat = _DISCOUNT_CACHE.get(key)
    if mat is None:
        with torch.inference_mode(False):  # cached: an ordinary tensor whatever mode builds it first
            t = torch.arange(n_steps, device=device)
            diff = (t.unsqueeze(0) - t.unsqueeze(1)).to(torch.float64)
            mat = torch.where(diff >= 0, float(gamma) ** diff.clamp(min=0), 0.0).to(dtype)
        _DISCOUNT_CACHE[key] = mat
    return mat


def discounted_returns(reward: torch.Tensor, gamma: float, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Reward-to-go ``G_t = Σ_{t' >= t} γ^(t'-t) r_t'`` along the time dim.

    Args:
        reward: ``[*B, T, N]`` per-agent rewards.
        gamma: discount.
        valid: optional ``[*B, T]`` mask; invalid steps contribute nothing.

    Examples:
        >>> import torch
        >>> discounted_returns(torch.tensor([[[1.0], [1.0]]]), 0.5).flatten().tolist()
        [1.5, 1.0]
    """
    if valid is not None:
        reward = reward * valid.unsqueeze(-1).to(reward.dtype)
    d = discount_matrix(reward.shape[-2], gamma, reward.dtype, reward.device)
    return torch.matmul(d, reward)


def discount_weights(n_steps: int, gamma: float, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """``[T]`` with ``γ^t`` (the cost of giving is discounted from the episode start)."""
    return discount_matrix(n_steps, gamma, dtype, device)[0]


def log_prob_and_entropy(probs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-probability of ``action`` and entropy of categorical ``probs`` ``[..., A]``."""
    logp_all = torch.log(probs)
    # gather does not broadcast: expand the index to the (possibly copied) batch of probs
    index = action.unsqueeze(-1).expand(*probs.shape[:-1], 1)
    logp = torch.gather(logp_all, -1, index).squeeze(-1)
    entropy = -(probs * logp_all).sum(-1)
    return logp, entropy


def reduce_episodes(x: torch.Tensor, n_param_dims: int, n_trailing: int) -> torch.Tensor:
    """Sum over time and average over the episode dims of ``[*P, *E, T, *trailing]``.

    The parameter dims ``P`` (seeds) and ``n_trailing`` trailing dims (agents) are kept, so
    every (seed, agent) slice holds its own objective. Averaging over the episode dims keeps
    the step size independent of how many episodes are collected per iteration (one episode
    reproduces the LIO reference exactly).
    """
    reduce_dims = tuple(range(n_param_dims, x.dim() - n_trailing))
    return x.sum(dim=reduce_dims) / n_episodes(x.shape, n_param_dims, n_trailing)


def n_episodes(shape: Sequence[int], n_param_dims: int, n_trailing: int = 0) -> int:
    """Episodes per parameter slice of a ``[*P, *E, T, *trailing]`` shape: ``Π E``.

    This is the divisor of :func:`reduce_episodes`.

    Examples:
        >>> n_episodes((4, 3, 5, 2), n_param_dims=1, n_trailing=1)  # 4 seeds, 3 episodes of 5 steps, 2 agents
        3
    """
    return math.prod(shape[n_param_dims : max(len(shape) - n_trailing - 1, n_param_dims)])


def sgd_step(
    params: Sequence[torch.Tensor],
    grads: Sequence[torch.Tensor],
    lr: R.RowValue,
    scale: float = 1.0,
    lead: int = 0,
) -> list[torch.Tensor]:
    """``θ + lr · scale · g`` for every tensor (gradient *ascent* on an objective).

    ``lr`` is a float, or one step size per row (a tensor of the parameter batch shape, whose
    dims start at dim ``lead`` of every tensor, :mod:`pimbot_rl.modules.rows`).
    """
    if R.is_rows(lr):
        return [p + R.scale_rows(lr * scale, g, lead) for p, g in zip(params, grads)]
    return [p + (lr * scale) * g for p, g in zip(params, grads)]


def check_coefficients(param_shape: Sequence[int] | None = None, **values) -> None:
    """Validate loss hyperparameters: finite real numbers, ``gamma`` in [0, 1], the rest >= 0.

    With ``param_shape`` (the parameter batch dims), every coefficient but ``gamma`` may also
    be a tensor of that shape, one value per row (:func:`~pimbot_rl.modules.rows.check_rows`).
    """
    for name, v in values.items():
        if isinstance(v, torch.Tensor) and param_shape is not None and name != "gamma":
            R.check_rows(name, v, param_shape)
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        if name == "gamma":
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"gamma must be in [0, 1], got {v}")
        elif v < 0:
            raise ValueError(f"{name} must be >= 0, got {v}")
