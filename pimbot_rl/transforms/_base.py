"""The base class of every PIMbot manipulation and defence.

A :class:`AgentTransform` is a TorchRL :class:`~torchrl.envs.transforms.Transform` whose maths
lives in one raw-tensor method, :meth:`AgentTransform.apply_to`, used everywhere:

* ``transform(td)`` / ``Compose`` on any tensordict (outside an env, in a replay buffer, as a
  module after the policy in a ``TensorDictSequential``);
* the act step (:mod:`pimbot_rl.transforms.act`) shared by the trainer's rollouts, evaluation,
  videos and the public policy :func:`~pimbot_rl.modules.make_lio_policy`, and the LIO loss;
* inside a :class:`~torchrl.envs.TransformedEnv` (act-time transforms rewrite the input of
  the base env, learn-time ones the output; see below for what is recorded).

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

**The right way to act with a manipulation** is to put it in the policy:
``env.rollout(T, make_lio_policy(policy, incentive, act_transforms=[t]))`` runs the act step
(sample -> move manipulations -> incentive on the executed joint action -> gift manipulations),
so the rollout records exactly what was executed, as the trainer does.

**Act-time transforms inside a TransformedEnv.** TorchRL applies inverse transforms to a
shallow *copy* of the step's input, so by itself ``env.rollout`` would record the policy's
action and incentive, not what the transform made the env execute. An act-time
:class:`AgentTransform` in a ``TransformedEnv`` therefore writes the executed values back into
the recorded tensors (in place), so recorded = executed, and refuses what it cannot make right:

* a *move* manipulation refuses (``RuntimeError``) when the policy already wrote an incentive:
  that incentive was computed on the intended move, LIO needs it on the executed joint action.
  Such a transform removes the incentive from the env's action spec (random actions of
  ``check_env_specs`` then carry none), and works with policies that give nothing (PG actors;
  a log-probability such an actor wrote stays the one of its own sample, which pimbot_rl's
  losses never read: they recompute log-probabilities of the recorded, executed moves);
* a *gift* manipulation refuses when the policy wrote no incentive to manipulate.

**Learn-time transforms inside a TransformedEnv** act on what the env outputs, where they name
it (``ReversePolicy(k, flip_entropy=False)`` negates ``("agents", "reward")``). A learn-time
transform of keys the env never outputs (the incentive matrix as received, the objective
scale: a learner computes them from the batch) refuses with a ``RuntimeError`` that names
``LIOLoss(..., learn_transforms=[...])``, when the env's specs are built: it would otherwise
change nothing, silently.

A transform attached to an env learns what it needs from the env's game core through
:meth:`AgentTransform.bind` (e.g. :class:`~pimbot_rl.transforms.BypassPolicy` learns the stay
action), so ``TransformedEnv(EscapeRoomEnv(2, 1), BypassPolicy(0))`` works.

Stochastic transforms (:attr:`AgentTransform.stochastic`) draw from per-seed counter-based
streams (:class:`~pimbot_rl.rng.SeedStreams`): with :meth:`AgentTransform.set_seeds` the
leading dim of the data is the seed dim and seed ``s`` draws the same numbers alone or among
other seeds. They draw once per call, so every step of a rollout must reach them (the
trainer's rollout then never stops early).
"""

from __future__ import annotations

import functools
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
    #: the transform rewrites every row (seed) alone, as a fixed function of that row's data and
    #: of its settings (:meth:`_repr_params`): no random draws, no statistics, no schedule. Two
    #: such transforms with equal settings on different condition groups of a pack may then be
    #: applied once to the whole batch (:func:`~pimbot_rl.transforms.groups.apply_chain`).
    row_wise: ClassVar[bool] = False
    #: whether the transform draws random numbers (from per-seed streams, see :meth:`set_seeds`)
    stochastic: ClassVar[bool] = False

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

    def bind(self, *, stay_action: int | None = None, n_actions: int | None = None) -> AgentTransform:
        """Learn what the transform needs from the game (default: nothing); returns ``self``.

        Called by the registry, by :func:`~pimbot_rl.modules.make_lio_policy` given an env,
        and when the transform runs inside a ``TransformedEnv`` of a pimbot_rl env.
        """
        return self

    def set_seeds(self, seeds: Sequence[int]) -> None:
        """Give a stochastic transform one random stream per seed (default: ignored).

        The leading dim of the data is then the seed dim (of size ``len(seeds)``).
        """

    def update(self, batch: TensorDictBase) -> None:
        """Update online statistics from a recorded batch (once per iteration; default: none)."""

    def update_keys(self) -> tuple[NestedKey, ...] | None:
        """The keys of the batch :meth:`update` reads (``None``: it may read any).

        A condition group hands its transform only these keys of its rows
        (:meth:`~pimbot_rl.transforms.groups.RowGroup.update`), which is cheaper than slicing
        the whole recorded batch.
        """
        return None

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
        if not any(next_tensordict.get(k, None) is not None for k in self.in_keys):
            raise RuntimeError(self._not_in_env_message())
        return self.forward(next_tensordict)

    def _not_in_env_message(self) -> str:
        """Why a learn-time transform refuses a TorchRL env whose output has none of its keys."""
        name = type(self).__name__
        return (
            f"{name} is a learn-time transform of {', '.join(map(repr, self.in_keys))}, which the env "
            "does not output (a learner computes it from the batch), so inside a TransformedEnv it "
            f"would change nothing; give it to the loss: LIOLoss(policy, incentive, "
            f"learn_transforms=[{name}(...)]) (or PGLoss(policy, learn_transforms=[...]))"
        )

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.stage != "act":
            return tensordict
        # inside a TransformedEnv, ``tensordict`` is a shallow copy of what the rollout records
        self._bind_to_container()
        name = type(self).__name__
        right_way = (
            f"put it in the policy instead: env.rollout(T, make_lio_policy(policy, incentive, "
            f"act_transforms=[{name}(...)])) on the env without this transform"
        )
        has_incentive = tensordict.get(keys.INCENTIVE, None) is not None
        if is_move_transform(self) and has_incentive:
            raise RuntimeError(
                f"{name} rewrites moves inside a TransformedEnv, but the policy already computed "
                "its incentives on the moves it intended (LIO computes them on the executed joint "
                f"action); {right_way}"
            )
        if not is_move_transform(self) and any(k not in self._gather(tensordict) for k in self.in_keys):
            raise RuntimeError(
                f"{name} manipulates the incentives the policy sends, but the policy wrote no "
                f"{self.in_keys[0]!r}; {right_way}"
            )
        out = self.apply_to(self._gather(tensordict))
        for k in self.out_keys:
            if k not in out:
                continue
            recorded = tensordict.get(k, None)
            if recorded is not None and recorded.shape == out[k].shape and out[k] is not recorded:
                with torch.no_grad():  # what the rollout records = what the env executes
                    recorded.copy_(out[k])
            else:
                tensordict.set(k, out[k])
        return tensordict

    def _attached_core(self):
        """The game core of the pimbot_rl env this transform is attached to, if any."""
        try:
            env = self.container
        except (AttributeError, ValueError):
            return None
        while env is not None and "base_env" in dir(type(env)):
            env = env.base_env
        core = getattr(env, "core", None) if env is not None else None
        # (a batched wrapper such as SerialEnv answers with a list of its workers' attributes)
        return core if hasattr(core, "stay_action") and hasattr(core, "n_actions") else None

    def _bind_to_container(self) -> None:
        if self.__dict__.get("_bound_to") is not None:
            return
        core = self._attached_core()
        if core is not None:
            self.bind(stay_action=core.stay_action, n_actions=core.n_actions)
            self.__dict__["_bound_to"] = core

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_output_spec(self, output_spec):
        if self.stage == "learn":
            # a learn-time transform acts on what the env outputs (a reward), or refuses now: on
            # the learner's keys (the incentives as received, the objective scale) it would be a
            # silent no-op
            outputs = set()
            for part in ("full_observation_spec", "full_reward_spec", "full_done_spec"):
                spec = output_spec.get(part, None)
                if spec is not None:
                    outputs |= {_normalize(k) for k in spec.keys(include_nested=True, leaves_only=True)}
            if not any(k in outputs for k in self.in_keys):
                raise RuntimeError(self._not_in_env_message())
        return output_spec

    def transform_input_spec(self, input_spec):
        if self.stage == "act" and is_move_transform(self):
            # inside a TransformedEnv a move manipulation refuses incentives computed on the
            # intended move (see the module docstring): the env's input then carries none
            key = ("full_action_spec", *keys.INCENTIVE)
            if input_spec.get(key, None) is not None:
                input_spec = input_spec.clone()
                del input_spec[key]
        return input_spec

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self._repr_params().items())
        return f"{type(self).__name__}({params})"

    def _repr_params(self) -> dict[str, Any]:
        return {"agent": self.agent}


def is_move_transform(transform) -> bool:
    """Whether an act-time transform rewrites the move (it writes ``("agents", "action")``)."""
    return keys.ACTION in tuple(getattr(transform, "out_keys", ()))


def _normalize(key: NestedKey) -> NestedKey:
    if isinstance(key, list):
        key = tuple(key)
    if isinstance(key, tuple) and len(key) == 1:
        key = key[0]
    return key


def agent_row(value: torch.Tensor, agent: int) -> torch.Tensor:
    """``[*B, N, N]`` bool mask of row ``agent`` without its diagonal entry.

    The masks are built once per (N, agent, device) and shared (read-only): transforms ask for
    them at every step of every rollout.
    """
    n = value.shape[-1]
    check_agent(agent, n)
    return _agent_row(n, agent, value.device)


def agent_entry(value: torch.Tensor, agent: int, agent_dim: int) -> torch.Tensor:
    """Bool mask selecting agent ``agent`` along ``agent_dim`` (negative) of ``value``'s shape (shared, read-only)."""
    n = value.shape[agent_dim]
    check_agent(agent, n)
    return _agent_entry(n, agent, agent_dim, value.device)


@functools.lru_cache(maxsize=256)
def _agent_row(n: int, agent: int, device: torch.device) -> torch.Tensor:
    with torch.inference_mode(False):  # (a normal tensor, even if first asked for in inference mode)
        mask = torch.zeros(n, n, dtype=torch.bool, device=device)
        mask[agent] = True
        mask[agent, agent] = False
    return mask


@functools.lru_cache(maxsize=256)
def _agent_entry(n: int, agent: int, agent_dim: int, device: torch.device) -> torch.Tensor:
    with torch.inference_mode(False):  # (a normal tensor, even if first asked for in inference mode)
        mask = torch.zeros(n, dtype=torch.bool, device=device)
        mask[agent] = True
        return mask.view(n, *([1] * (-agent_dim - 1)))


LEAD_DIMS = keys.LEAD_DIMS
