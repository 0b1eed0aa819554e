"""Independent per-agent (and per-seed) MLPs evaluated as one batched matmul per layer.

pimbot_rl trains ``S`` independent seeds of ``N`` independent agents in one process. Every
layer therefore holds a stacked weight of shape ``[*P, N, in, out]`` where ``P`` are the
*parameter batch dims* (``(S,)`` with vectorised seeds, ``()`` without). An input of shape
``[*P, *E, N, in]`` (any extra dims ``E`` between the parameter dims and the agent dim, e.g.
episodes and time) is mapped to ``[*P, *E, N, out]`` — agent ``n`` of seed ``s`` only ever
sees its own weights, so no information crosses agents or seeds.

The forward pass is also available as a pure function, :func:`agent_mlp`, so the LIO
lookahead can evaluate the same network with updated parameters θ̂ that carry a graph.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn


def _broadcast_param(p: torch.Tensor, n_param_dims: int, n_extra: int, core_dims: int) -> torch.Tensor:
    """Insert ``n_extra`` singleton dims after the parameter batch dims of ``p``."""
    if n_extra == 0:
        return p
    shape = p.shape
    return p.view(*shape[:n_param_dims], *([1] * n_extra), *shape[n_param_dims:])


def agent_mlp(
    x: torch.Tensor,
    weights: Sequence[torch.Tensor],
    biases: Sequence[torch.Tensor | None],
    n_param_dims: int,
    activation=torch.relu,
) -> torch.Tensor:
    """Evaluate a stack of per-agent MLPs.

    Args:
        x: ``[*P, *E, N, in]`` inputs. Leading dims of size 1 broadcast against ``P``.
        weights: per layer ``[*P, N, in_l, out_l]``.
        biases: per layer ``[*P, N, out_l]`` or ``None`` (no bias).
        n_param_dims: ``len(P)``.
        activation: applied after every layer but the last.

    Returns:
        ``[*P, *E, N, out]``.
    """
    n_extra = x.dim() - n_param_dims - 2
    if n_extra < 0:
        raise ValueError(
            f"input of shape {list(x.shape)} has fewer dims than the {n_param_dims} parameter "
            "batch dims + (n_agents, features) the network expects"
        )
    h = x
    last = len(weights) - 1
    for l, (w, b) in enumerate(zip(weights, biases)):
        w = _broadcast_param(w, n_param_dims, n_extra, 3)
        h = torch.matmul(h.unsqueeze(-2), w).squeeze(-2)
        if b is not None:
            h = h + _broadcast_param(b, n_param_dims, n_extra, 2)
        if l != last:
            h = activation(h)
    return h


class AgentMLP(nn.Module):
    """A stack of independent MLPs, one per (seed, agent), evaluated in one batched pass.

    Weights are initialised like TensorFlow's ``tf.layers.dense`` (Glorot-uniform kernels,
    zero biases), as in the LIO reference implementation, each (seed, agent) slice drawn
    independently.

    Args:
        in_features: input size.
        hidden: hidden layer sizes, e.g. ``(64, 32)``.
        out_features: output size.
        n_agents: N.
        param_shape: parameter batch dims ``P``, e.g. ``(n_seeds,)``; ``()`` for none.
        out_bias: whether the last layer has a bias.
        generators: optional list of ``prod(P)`` generators, one per slice of ``P``, used for
            initialisation (vectorised seeds: one generator per seed).

    Examples:
        >>> import torch
        >>> mlp = AgentMLP(7, (64, 32), 3, n_agents=2, param_shape=(5,))
        >>> mlp(torch.zeros(5, 8, 2, 7)).shape  # 5 seeds, 8 episodes, 2 agents
        torch.Size([5, 8, 2, 3])
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int],
        out_features: int,
        n_agents: int,
        param_shape: Sequence[int] = (),
        out_bias: bool = True,
        generators: Sequence[torch.Generator] | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        for name, v in (("in_features", in_features), ("out_features", out_features),
                        ("n_agents", n_agents)):
            if int(v) < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        if any(int(h) < 1 for h in hidden):
            raise ValueError(f"hidden sizes must be >= 1, got {list(hidden)}")
        self.in_features = int(in_features)
        self.out_features = int(out_features)
        self.hidden = tuple(int(h) for h in hidden)
        self.n_agents = int(n_agents)
        self.param_shape = tuple(int(p) for p in param_shape)
        self.out_bias = bool(out_bias)
        sizes = [self.in_features, *self.hidden, self.out_features]
        self.n_layers = len(sizes) - 1
        n_slices = math.prod(self.param_shape)
        if generators is not None and len(generators) != n_slices:
            raise ValueError(f"need {n_slices} generators (one per parameter slice), got {len(generators)}")
        for l in range(self.n_layers):
            fan_in, fan_out = sizes[l], sizes[l + 1]
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            w = torch.empty(n_slices, self.n_agents, fan_in, fan_out, dtype=dtype)
            for s in range(n_slices):
                g = None if generators is None else generators[s]
                w[s].uniform_(-bound, bound, generator=g)
            self.register_parameter(f"weight{l}", nn.Parameter(w.view(*self.param_shape, *w.shape[1:])))
            if l < self.n_layers - 1 or self.out_bias:
                b = torch.zeros(*self.param_shape, self.n_agents, fan_out, dtype=dtype)
                self.register_parameter(f"bias{l}", nn.Parameter(b))
            else:
                self.register_parameter(f"bias{l}", None)

    @property
    def n_param_dims(self) -> int:
        return len(self.param_shape)

    def weights(self) -> list[torch.Tensor]:
        return [getattr(self, f"weight{l}") for l in range(self.n_layers)]

    def biases(self) -> list[torch.Tensor | None]:
        return [getattr(self, f"bias{l}") for l in range(self.n_layers)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return agent_mlp(x, self.weights(), self.biases(), self.n_param_dims)

    def extra_repr(self) -> str:
        return (
            f"in={self.in_features}, hidden={self.hidden}, out={self.out_features}, "
            f"n_agents={self.n_agents}, param_shape={self.param_shape}, out_bias={self.out_bias}"
        )
