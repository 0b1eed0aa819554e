"""Independent per-agent (and per-seed) MLPs evaluated as one batched matmul per layer.

pimbot_rl trains ``S`` independent seeds of ``N`` independent agents in one process. Every
layer therefore holds a stacked weight of shape ``[*P, N, in, out]`` where ``P`` are the
*parameter batch dims* (``(S,)`` with vectorised seeds, ``()`` without). An input of shape
``[*P, *E, N, in]`` (any extra dims ``E`` between the parameter dims and the agent dim, e.g.
episodes and time) is mapped to ``[*P, *E, N, out]`` — agent ``n`` of seed ``s`` only ever
sees its own weights, so no information crosses agents or seeds.

The forward pass is defined once, :func:`block_forward` (one batched matmul per layer on
``[(seed, agent) blocks, rows, features]``). :func:`agent_mlp` (the pure function the LIO
lookahead evaluates with updated parameters θ̂ that carry a graph), :class:`PreparedMLP` (the
rollouts' no-grad fast path) and the per-sample gradient factors of
:meth:`~pimbot_rl.modules.PolicyNet.log_prob_grad_features` all call it, with the network's
``activation``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import nn

Activation = Callable[[torch.Tensor], torch.Tensor]


def to_blocks(x: torch.Tensor, param_shape: Sequence[int]) -> tuple[torch.Tensor, torch.Size]:
    """``[*P, *E, N, in] -> [prod(P)·N, prod(E), in]``: one block of rows per (parameter slice, agent).

    Leading dims of size 1 broadcast against ``P``. Returns the blocks and ``E``.
    """
    p = len(param_shape)
    if x.dim() < p + 2:
        raise ValueError(
            f"input of shape {list(x.shape)} has fewer dims than the {p} parameter "
            "batch dims + (n_agents, features) the network expects"
        )
    if tuple(x.shape[:p]) != tuple(param_shape):
        x = x.expand(*param_shape, *x.shape[p:])
    extra_shape = x.shape[p:-2]
    rows = math.prod(extra_shape)
    if rows == 1:  # [*P, 1.., N, in] is already [prod(P)·N, 1, in] in memory
        return x.reshape(-1, 1, x.shape[-1]), extra_shape
    return x.movedim(-2, p).reshape(-1, rows, x.shape[-1]), extra_shape


def from_blocks(
    h: torch.Tensor, param_shape: Sequence[int], n_agents: int, extra_shape: torch.Size
) -> torch.Tensor:
    """The inverse of :func:`to_blocks`: ``[prod(P)·N, prod(E), out] -> [*P, *E, N, out]``."""
    if math.prod(extra_shape) == 1:
        return h.view(*param_shape, *extra_shape, n_agents, h.shape[-1])
    out = h.view(*param_shape, n_agents, *extra_shape, h.shape[-1])
    return out.movedim(len(param_shape), -2)


def block_forward(
    h: torch.Tensor,
    weights: Sequence[torch.Tensor],
    biases: Sequence[torch.Tensor | None],
    activation: Activation = torch.relu,
    trace: list | None = None,
) -> torch.Tensor:
    """THE forward pass of pimbot_rl's MLPs, on blocks: one batched matmul (+ activation) per layer.

    Every other forward (:func:`agent_mlp`, :class:`PreparedMLP`, the per-sample gradient
    factors of :meth:`~pimbot_rl.modules.PolicyNet.log_prob_grad_features`) calls it.

    Args:
        h: ``[blocks, rows, in]`` (see :func:`to_blocks`).
        weights: per layer ``[blocks, in_l, out_l]``.
        biases: per layer ``[blocks, 1, out_l]`` or ``None``.
        activation: applied after every layer but the last.
        trace: if given, receives ``(input, pre-activation)`` of every layer (for backprop by hand).
    """
    last = len(weights) - 1
    for l, (w, b) in enumerate(zip(weights, biases)):
        z = torch.bmm(h, w) if b is None else torch.baddbmm(b, h, w)
        if trace is not None:
            trace.append((h, z))
        h = activation(z) if l != last else z
    return h


def block_weights(
    weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor | None]
) -> tuple[list[torch.Tensor], list[torch.Tensor | None]]:
    """Per-layer ``[*P, N, in, out]`` / ``[*P, N, out]`` parameters as :func:`block_forward` blocks."""
    return (
        [w.reshape(-1, w.shape[-2], w.shape[-1]) for w in weights],
        [None if b is None else b.reshape(-1, 1, b.shape[-1]) for b in biases],
    )


def activation_derivative(
    activation: Activation, z: torch.Tensor, out: torch.Tensor | None = None
) -> torch.Tensor:
    """``activation'(z)`` elementwise (ReLU and tanh in closed form, any other by autograd)."""
    if activation is torch.relu or activation is torch.nn.functional.relu:
        return (z > 0).to(z.dtype)
    if activation is torch.tanh:
        t = torch.tanh(z) if out is None else out
        return 1.0 - t * t
    with torch.enable_grad(), torch.inference_mode(False):
        x = z.detach().clone().requires_grad_(True)
        (g,) = torch.autograd.grad(activation(x).sum(), x)
    return g


def agent_mlp(
    x: torch.Tensor,
    weights: Sequence[torch.Tensor],
    biases: Sequence[torch.Tensor | None],
    n_param_dims: int,
    activation: Activation = torch.relu,
) -> torch.Tensor:
    """Evaluate a stack of per-agent MLPs with one batched matmul per layer.

    Args:
        x: ``[*P, *E, N, in]`` inputs. Leading dims of size 1 broadcast against ``P``.
        weights: per layer ``[*P, N, in_l, out_l]``.
        biases: per layer ``[*P, N, out_l]`` or ``None`` (no bias).
        n_param_dims: ``len(P)``.
        activation: applied after every layer but the last.

    Returns:
        ``[*P, *E, N, out]``.
    """
    w0 = weights[0]
    param_shape = w0.shape[:n_param_dims]
    h, extra_shape = to_blocks(x, param_shape)
    h = block_forward(h, *block_weights(weights, biases), activation)
    return from_blocks(h, param_shape, w0.shape[n_param_dims], extra_shape)


class PreparedMLP:
    """An :func:`agent_mlp` with its weights pre-reshaped for repeated no-grad calls.

    Used by the trainer's rollouts, which evaluate the same parameters at every step: the
    per-call work is then one ``baddbmm`` (+ activation) per layer, through the same
    :func:`block_forward` as :func:`agent_mlp`.
    """

    def __init__(self, weights, biases, n_param_dims: int, activation: Activation = torch.relu) -> None:
        w0 = weights[0]
        self.param_shape = tuple(w0.shape[:n_param_dims])
        self.n_param_dims = n_param_dims
        self.n_agents = w0.shape[n_param_dims]
        self.weights, self.biases = block_weights(weights, biases)
        self.activation = activation
        self.out_features = weights[-1].shape[-1]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``[*P, *E, N, in] -> [*P, *E, N, out]`` with the prepared weights (as :func:`agent_mlp`)."""
        h, extra_shape = to_blocks(x, self.param_shape)
        h = block_forward(h, self.weights, self.biases, self.activation)
        return from_blocks(h, self.param_shape, self.n_agents, extra_shape)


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
        activation: elementwise activation after every hidden layer (ReLU, as LIO); every
            forward of the network (acting, losses, gradient kernels) uses it.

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
        activation: Activation = torch.relu,
    ) -> None:
        super().__init__()
        if not callable(activation):
            raise ValueError(f"activation must be a callable (e.g. torch.tanh), got {activation!r}")
        self.activation = activation
        for name, v in (("in_features", in_features), ("out_features", out_features), ("n_agents", n_agents)):
            check_size(name, v)
        if isinstance(hidden, (str, bytes)) or not hasattr(hidden, "__iter__"):
            raise ValueError(f"hidden must be a sequence of layer sizes, got {hidden!r}")
        for h in hidden:
            check_size("hidden sizes", h)
        if isinstance(param_shape, (str, bytes)) or not hasattr(param_shape, "__iter__"):
            raise ValueError(f"param_shape must be a sequence of sizes, e.g. (n_seeds,), got {param_shape!r}")
        for d in param_shape:
            check_size("param_shape entries", d)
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
        """``len(param_shape)``: how many leading dims of every parameter are seed dims."""
        return len(self.param_shape)

    def weights(self) -> list[torch.Tensor]:
        """The weight of every layer, first layer first, each ``[*P, N, in_l, out_l]``."""
        return [getattr(self, f"weight{l}") for l in range(self.n_layers)]

    def biases(self) -> list[torch.Tensor | None]:
        """The bias of every layer, each ``[*P, N, out_l]``, or ``None`` for a layer without one."""
        return [getattr(self, f"bias{l}") for l in range(self.n_layers)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[*P, *E, N, in] -> [*P, *E, N, out]``: every (seed, agent) MLP on its own inputs."""
        return agent_mlp(x, self.weights(), self.biases(), self.n_param_dims, self.activation)

    def split(self, params: Sequence[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor | None]]:
        """Split a flat ``[w0, b0, w1, b1, ...]`` list (no entry for a missing bias)."""
        it = iter(params)
        weights, biases = [], []
        for l in range(self.n_layers):
            weights.append(next(it))
            biases.append(next(it) if getattr(self, f"bias{l}") is not None else None)
        return weights, biases

    def extra_repr(self) -> str:
        """The sizes, agents and parameter batch shape, for the module's repr."""
        return (
            f"in={self.in_features}, hidden={self.hidden}, out={self.out_features}, "
            f"n_agents={self.n_agents}, param_shape={self.param_shape}, out_bias={self.out_bias}"
        )


def check_size(name: str, value, minimum: int = 1) -> int:
    """An integer size ``>= minimum`` (Python or numpy/torch integer, never a float or bool)."""
    import operator

    if isinstance(value, bool):
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    try:
        v = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}") from None
    if v < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {v}")
    return v
