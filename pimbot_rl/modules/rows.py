"""Hyperparameters per row of the seed dim: a float when every row agrees, else a tensor.

A packed trainer (:mod:`pimbot_rl.trainers.packed`) trains several jobs as row blocks of one
batch, and the jobs of a hyperparameter sweep differ in their learning rates, coefficients,
``r_max`` or ε schedule. Every consumer of such a value (the networks, the losses, the
optimisers) therefore takes either a Python float, used exactly as before, or a tensor of the
parameter batch shape ``P`` (``[n_rows]``), one value per row, broadcast over each tensor's
other dims.

:func:`per_row` is the one place that decides which of the two a value becomes: a float
whenever the rows agree (every run alone, and every pack whose jobs agree), so that those
runs compute exactly what they computed before per-row values existed; a ``float64`` tensor
only when the rows differ. Consumers never re-decide: they validate the value
(:func:`check_rows`) and apply it (:func:`scale_rows`, :func:`row_view`).

The tensors are ``float64`` and are cast to the working dtype where they meet a tensor. A
float meets a ``float32`` tensor as its ``float32`` rounding, and arithmetic between floats
happens in double precision; a row of a ``float64`` tensor therefore gives the value the
float would (``1 - ε`` computed in double, then rounded, in both cases).

Examples:
    >>> import torch
    >>> per_row([1e-3, 1e-3, 1e-3])
    0.001
    >>> per_row([1e-3, 1e-3, 3e-3]).tolist()
    [0.001, 0.001, 0.003]
    >>> x = torch.ones(3, 2)
    >>> scale_rows(2.0, x).tolist() == (2.0 * x).tolist(), scale_rows(per_row([1.0, 2.0, 3.0]), x)[:, 0].tolist()
    (True, [1.0, 2.0, 3.0])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

RowValue = float | torch.Tensor
"""A hyperparameter of every row: a float, or a tensor of the parameter batch shape."""


def per_row(values: Sequence[float], *, device: torch.device | str | None = None) -> RowValue:
    """``values`` (one per row) as one number if they are all equal, else a ``float64`` ``[n]`` tensor.

    The number is the rows' value as given (what a run alone has always passed on).

    Examples:
        >>> per_row([0.5, 0.5]), per_row([0.5, 0.25]).dtype
        (0.5, torch.float64)
    """
    given = list(values)
    if not given:
        raise ValueError("per_row needs at least one row")
    floats = [float(v) for v in given]
    if all(v == floats[0] for v in floats):
        return given[0]
    return torch.tensor(floats, dtype=torch.float64, device=device)


def is_rows(value: object) -> bool:
    """Whether ``value`` is a per-row tensor (rather than one float for every row)."""
    return isinstance(value, torch.Tensor)


def row_value(value: RowValue) -> RowValue:
    """A validated value as consumers store it: ``float(value)``, or the tensor as ``float64``."""
    if isinstance(value, torch.Tensor):
        return value.detach().to(torch.float64)
    return float(value)


def check_rows(
    name: str,
    value: torch.Tensor,
    shape: Sequence[int],
    *,
    low: float = 0.0,
    low_open: bool = False,
    high: float | None = None,
) -> torch.Tensor:
    """Validate a per-row ``value``: the parameter batch shape ``shape``, finite, within bounds.

    Returns it as ``float64``. Raises ``ValueError`` naming ``name`` (a tensor of the wrong
    length, a NaN, a value out of ``[low, high]``, or ``(low, high]`` with ``low_open``).

    Examples:
        >>> check_rows("lr_actor", torch.tensor([1e-3, 2e-3]), (3,))
        Traceback (most recent call last):
        ...
        ValueError: lr_actor: a per-row value must have the parameter batch shape [3] (one value per row), got shape [2]
    """
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor, got {type(value).__name__}")
    if tuple(value.shape) != tuple(shape):
        raise ValueError(
            f"{name}: a per-row value must have the parameter batch shape {list(shape)} "
            f"(one value per row), got shape {list(value.shape)}"
        )
    if value.is_complex() or value.dtype == torch.bool:
        raise ValueError(f"{name}: a per-row value must be a real tensor, got {value.dtype}")
    v = value.detach().to(torch.float64)
    bad_low = (v <= low) if low_open else (v < low)
    bad = ~torch.isfinite(v) | bad_low
    if high is not None:
        bad |= v > high
    if bool(bad.any()):
        lo = "(" if low_open else "["
        hi = "inf)" if high is None else f"{high}]"
        raise ValueError(
            f"{name} must be finite and in {lo}{low}, {hi} in every row, got {v.flatten().tolist()}"
        )
    return v


def row_view(value: RowValue, ndim: int, lead: int = 0, like: torch.Tensor | None = None) -> RowValue:
    """``value`` ready to broadcast against a tensor of ``ndim`` dims whose row dims start at ``lead``.

    A float comes back as it is; a tensor of shape ``P`` becomes ``[1]*lead + P + [1]*rest``,
    in the dtype and on the device of ``like`` if given.
    """
    if not isinstance(value, torch.Tensor):
        return value
    if like is not None:
        value = value.to(device=like.device, dtype=like.dtype)
    rest = ndim - lead - value.dim()
    if rest < 0 or lead < 0:
        raise ValueError(
            f"a per-row value of shape {list(value.shape)} does not fit {ndim} dims after {lead}"
        )
    return value.view(*([1] * lead), *value.shape, *([1] * rest))


def scale_rows(value: RowValue, x: torch.Tensor, lead: int = 0) -> torch.Tensor:
    """``value * x``: a float exactly so, a per-row tensor row by row (row dims of ``x`` from ``lead``)."""
    if not isinstance(value, torch.Tensor):
        return value * x
    return row_view(value, x.dim(), lead, like=x) * x


def all_zero(value: RowValue) -> bool:
    """Whether every row's value is 0 (what the ``cost_coeff == 0`` shortcuts test)."""
    if isinstance(value, torch.Tensor):
        return bool((value == 0).all())
    return value == 0.0


def any_positive(value: RowValue) -> bool:
    """Whether some row's value is > 0."""
    if isinstance(value, torch.Tensor):
        return bool((value > 0).any())
    return value > 0
