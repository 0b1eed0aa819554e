"""The base class of every PIMbot manipulation and defence.

A :class:`AgentTransform` is a TorchRL :class:`~torchrl.envs.transforms.Transform` whose maths
lives in one raw-tensor method, :meth:`AgentTransform.apply_to`, used everywhere:

* ``transform(td)`` / ``Compose`` on any tensordict (outside an env, in a replay buffer, as a
  module after the policy in a ``TensorDictSequential``);
* inside a :class:`~torchrl.envs.TransformedEnv` (act-time transforms rewrite the input of
  the base env, learn-time ones the output);
* the trainer's fast rollouts and the LIO loss, which call :meth:`apply_to` on dicts of tensors.

Two stages:

``"act"``
    rewrites what an agent *does* (its move ``("agents", "action")`` or the incentive row it
    sends in ``("agents", "incentive")``) before the env sees it. What it writes is what is
    executed, recorded and learned from. In the LIO loss the incentives are recomputed from η
    and :meth:`AgentTransform.replay` re-applies the manipulation, so a constant carries no
    gradient.
``"learn"``
    rewrites what an agent *learns from*: the incentive matrix (row = giver, column =
    receiver), the extrinsic reward or the per-agent objective scale, in the learning view of
    the loss. Reported metrics never see it.

A transform touches only the entries it names (agent ``k``'s row, column or entry of the keys
in ``in_keys``) and writes to ``out_keys`` (by default the same keys).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from pimbot_rl import keys


def check_agent(agent: Any, n_agents: int | None = None, name: str = "agent") -> int:
    """Validate an agent index (``0 <= agent < n_agents`` when ``n_agents`` is known)."""
    if isinstance(agent, bool) or not isinstance(agent, int):
        raise ValueError(f"{name} must be an int agent index, got {agent!r}")
    if agent < 0:
        raise ValueError(f"{name} must be >= 0, got {agent}")
    if n_agents is not None and agent >= n_agents:
        raise ValueError(f"{name} must be in [0, {n_agents}) for {n_agents} agents, got {agent}")
    return agent


class AgentTransform(Transform):
    """Base class: rewrite agent ``agent``'s entries of named keys.

    Subclasses set :attr:`stage` and :attr:`adversarial` and implement :meth:`apply_to`.

    Args:
        agent: the agent whose entries are rewritten (``None`` for transforms that protect
            every receiver, e.g. defences).
        in_keys: keys read (and, by default, written).
        out_keys: keys written, aligned with ``in_keys``.
    """

    stage: ClassVar[str] = "act"
    adversarial: ClassVar[bool] = True
    #: keys that are read but never written (e.g. the joint action for action-dependent attacks)
    read_keys: ClassVar[tuple[NestedKey, ...]] = ()

    def __init__(
        self,
        agent: int | None,
        *,
        in_keys: Sequence[NestedKey],
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        in_keys = [_normalize(k) for k in in_keys]
        out_keys = list(in_keys) if out_keys is None else [_normalize(k) for k in out_keys]
        if len(out_keys) != len(in_keys):
            raise ValueError(f"out_keys {out_keys} must align with in_keys {in_keys}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.agent = None if agent is None else check_agent(agent)
        if self.stage == "act":
            # inside a TransformedEnv an act-time transform rewrites the input of the base env
            self.in_keys_inv = list(in_keys)
            self.out_keys_inv = list(out_keys)

    # ------------------------------------------------------------- the maths
    def apply_to(self, data: dict[NestedKey, torch.Tensor]) -> dict[NestedKey, torch.Tensor]:
        """Return a copy of ``data`` with this transform applied (raw tensors, no tensordict).

        ``data`` holds (at least) ``in_keys`` and :attr:`read_keys`; entries of other keys
        are passed through untouched. Results go to ``out_keys``.
        """
        out = dict(data)
        for key_in, key_out in zip(self.in_keys, self.out_keys):
            if key_in in data:
                out[key_out] = self.transform_tensor(key_in, data[key_in], data)
        return out

    def transform_tensor(
        self, key: NestedKey, value: torch.Tensor, data: dict[NestedKey, torch.Tensor]
    ) -> torch.Tensor:  # pragma: no cover - abstract
        """Transform one tensor; ``data`` gives access to the other keys (e.g. the action)."""
        raise NotImplementedError(f"{type(self).__name__} must implement transform_tensor")

    def replay(
        self, data: dict[NestedKey, torch.Tensor], recorded: torch.Tensor | None
    ) -> dict[NestedKey, torch.Tensor]:
        """Re-apply an act-time manipulation to incentives recomputed from η (LIO loss).

        ``data`` holds the recomputed incentive, the recorded joint action and observation;
        ``recorded`` is the incentive actually sent. The default re-applies :meth:`apply_to`.
        """
        return self.apply_to(data)

    def update(self, batch: TensorDictBase) -> None:
        """Update online statistics from a recorded batch (once per iteration; default: none)."""

    def set_episode(self, episode: int) -> None:
        """Tell a scheduled transform the current training episode (default: ignored)."""

    # ------------------------------------------------------- TorchRL plumbing
    def _gather(self, td: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        data = {}
        for k in (*self.in_keys, *self.read_keys):
            v = td.get(k, None)
            if v is not None:
                data[k] = v
        return data

    def _write(self, td: TensorDictBase, data: dict[NestedKey, torch.Tensor]) -> TensorDictBase:
        for k in self.out_keys:
            if k in data:
                td.set(k, data[k])
        return td

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict, self.apply_to(self._gather(tensordict)))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.stage == "act":
            return next_tensordict  # act-time transforms act on the env's input (see _inv_call)
        return self.forward(next_tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.stage != "act":
            return tensordict
        return self.forward(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_output_spec(self, output_spec):
        return output_spec

    def transform_input_spec(self, input_spec):
        return input_spec

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self._repr_params().items())
        return f"{type(self).__name__}({params})"

    def _repr_params(self) -> dict[str, Any]:
        return {"agent": self.agent}


def _normalize(key: NestedKey) -> NestedKey:
    if isinstance(key, list):
        key = tuple(key)
    if isinstance(key, tuple) and len(key) == 1:
        key = key[0]
    return key


def agent_row(value: torch.Tensor, agent: int) -> torch.Tensor:
    """``[*B, N, N]`` bool mask of row ``agent`` without its diagonal entry."""
    n = value.shape[-1]
    check_agent(agent, n)
    mask = torch.zeros(n, n, dtype=torch.bool, device=value.device)
    mask[agent] = True
    mask[agent, agent] = False
    return mask


def agent_entry(value: torch.Tensor, agent: int, agent_dim: int) -> torch.Tensor:
    """Bool mask selecting agent ``agent`` along ``agent_dim`` (negative) of ``value``'s shape."""
    n = value.shape[agent_dim]
    check_agent(agent, n)
    mask = torch.zeros(n, dtype=torch.bool, device=value.device)
    mask[agent] = True
    return mask.view(n, *([1] * (-agent_dim - 1)))


LEAD_DIMS = keys.LEAD_DIMS
