"""What the objectives need from a network: protocols (:class:`typing.Protocol`) and their lookup.

The losses of :mod:`pimbot_rl.objectives` never call a network's ``forward``: they evaluate it at
explicit parameters (θ, θ̂ or a stack of giver copies of θ̂), so a network is usable by them if it
offers the few functional methods below. :class:`~pimbot_rl.modules.PolicyNet` and
:class:`~pimbot_rl.modules.IncentiveNet` implement them; another architecture (tabular logits,
a convolutional torso) only has to do the same.

Members are looked up on the module itself (:func:`inspect.getattr_static`, as Python 3.12's
runtime protocol checks do), so a wrapper that forwards attributes, such as a
``TensorDictModule`` around the network, is passed over and the network inside it is found.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch
from torch import nn


@runtime_checkable
class FunctionalPolicy(Protocol):
    """A per-agent policy evaluated at explicit parameters.

    This is what :class:`~pimbot_rl.objectives.PGLoss` and :class:`~pimbot_rl.objectives.LIOLoss`
    call. Parameters are a list of tensors, each ``[*P, N, ...]`` (``P`` the seed dims of
    ``param_shape``, ``N`` the agents); observations are ``[*P?, *B, N, obs]``.
    """

    n_agents: int

    @property
    def param_shape(self) -> tuple[int, ...]:
        """The parameter batch dims ``P``, e.g. ``(n_seeds,)``."""
        ...

    def parameter_list(self) -> list[torch.Tensor]:
        """θ in the order :meth:`functional` takes it; in-place updates of these tensors move θ."""
        ...

    def functional(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        epsilon: torch.Tensor | float | None = None,
        n_param_dims: int | None = None,
    ) -> torch.Tensor:
        """Action probabilities ``[..., N, |A|]`` under ``params`` (differentiable in them).

        ``n_param_dims`` leading dims of every parameter are batch dims (default: ``len(param_shape)``;
        the lookahead passes one more for its stack of giver copies).
        """
        ...

    def functional_log_probs(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        epsilon: float | None = None,
        n_param_dims: int | None = None,
    ) -> torch.Tensor:
        """``log`` of :meth:`functional` (a numerically stable one where it can be)."""
        ...


@runtime_checkable
class FirstOrderPolicy(FunctionalPolicy, Protocol):
    """A :class:`FunctionalPolicy` that also gives per-sample gradient factors.

    ``LIOLoss(lookahead_mode="first_order")`` contracts them into gradient kernels (docs/SCIENCE.md §3.6).
    """

    def log_prob_grad_features(
        self,
        params: Sequence[torch.Tensor],
        obs: torch.Tensor,
        action: torch.Tensor,
        epsilon: float | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer ``(A_l, Δ_l)``: inputs and back-propagated errors of ``log π(action | obs)``.

        The layout is the one :func:`~pimbot_rl.modules.lio.gradient_kernel` contracts.
        """
        ...


@runtime_checkable
class FunctionalIncentive(Protocol):
    """A per-agent incentive function evaluated at explicit parameters.

    This is what :class:`~pimbot_rl.objectives.LIOLoss` calls; row ``i`` of its output is what agent
    ``i`` gives.
    """

    n_agents: int
    r_max: float | torch.Tensor
    """incentives lie in ``[0, r_max]`` (a tensor: one per row of the parameter batch dims)"""

    @property
    def param_shape(self) -> tuple[int, ...]:
        """The parameter batch dims ``P``; must equal the policy's."""
        ...

    def parameter_list(self) -> list[torch.Tensor]:
        """η in the order :meth:`functional` takes it."""
        ...

    def functional(
        self, params: Sequence[torch.Tensor], obs: torch.Tensor, action: torch.Tensor
    ) -> torch.Tensor:
        """Incentives ``[*B, N, N]`` (row = giver, diagonal zero) given the joint action ``[*B, N]``."""
        ...


#: the pimbot_rl network that implements each interface, named in error messages
_IMPLEMENTATIONS = {
    FunctionalPolicy: "PolicyNet",
    FirstOrderPolicy: "PolicyNet",
    FunctionalIncentive: "IncentiveNet",
}


def interface_members(interface: type) -> list[str]:
    """The public attributes and methods an interface asks for, in definition order.

    Examples:
        >>> interface_members(FunctionalIncentive)
        ['n_agents', 'r_max', 'param_shape', 'parameter_list', 'functional']
    """
    if not getattr(interface, "_is_protocol", False):
        raise TypeError(f"expected a typing.Protocol, got {interface!r} (use isinstance for a class)")
    names: dict[str, None] = {}
    for base in reversed(interface.__mro__):
        if base in (object, Protocol) or not getattr(base, "_is_protocol", False):
            continue
        for name in [*getattr(base, "__annotations__", {}), *vars(base)]:
            if not name.startswith("_"):
                names[name] = None
    return list(names)


def missing_members(obj: object, interface: type) -> list[str]:
    """The members of ``interface`` that ``obj`` itself does not define (``[]``: it conforms)."""
    sentinel = object()
    return [n for n in interface_members(interface) if inspect.getattr_static(obj, n, sentinel) is sentinel]


def _describe(interface: type) -> str:
    example = _IMPLEMENTATIONS.get(interface)
    return interface.__name__ + (f" (e.g. a {example})" if example else "")


def check_interface(obj: object, interface: type, what: str = "module") -> None:
    """Raise a :class:`TypeError` naming the members of ``interface`` that ``obj`` lacks."""
    missing = missing_members(obj, interface)
    if missing:
        raise TypeError(
            f"{what}: {type(obj).__name__} is not a {_describe(interface)}: it lacks {', '.join(missing)}"
        )


def find_submodule(module: nn.Module, interface: type, what: str = "module") -> nn.Module:
    """The first submodule of ``module`` (itself included) that offers every member of ``interface``.

    Raises a :class:`TypeError` that names what the closest candidate lacks.

    Examples:
        >>> from pimbot_rl.modules import PolicyNet, make_actor
        >>> pol = PolicyNet(7, 3, 2)
        >>> find_submodule(make_actor(pol), FunctionalPolicy) is pol
        True
        >>> missing_members(torch.nn.Linear(2, 2), FunctionalPolicy)  # what the TypeError would name
        ['n_agents', 'param_shape', 'parameter_list', 'functional', 'functional_log_probs']
    """
    best: tuple[nn.Module, list[str]] | None = None
    for m in module.modules():
        missing = missing_members(m, interface)
        if not missing:
            return m
        if best is None or len(missing) < len(best[1]):
            best = (m, missing)
    assert best is not None  # modules() yields the module itself
    raise TypeError(
        f"{what}: expected a module containing a {_describe(interface)}; the closest, "
        f"{type(best[0]).__name__}, lacks {', '.join(best[1])}"
    )
