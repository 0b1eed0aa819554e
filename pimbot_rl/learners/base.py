"""The learner plug-in: what a run trains, how one iteration updates it, and what its checkpoint holds.

A :class:`Learner` owns its networks (one set of parameters per row: seeds, and the jobs of a
pack), its loss and optimisers. The trainer's loop names no learner: it collects a rollout with
the learner's acting networks, hands it to :meth:`Learner.update` together with a way to collect
more (LIO collects τ̂ with θ̂), and saves, restores, slices and checks the learner's state through
this interface. A new learner is one module, its preset ``configs/algorithm/<name>.yaml`` and
one line of :data:`pimbot_rl.learners.LEARNERS`.

The checkpoint layout is the learner's :meth:`~Learner.state_dict`: the entries of
:attr:`Learner.row_entries`, whose tensors have the row dim first (a packed job's checkpoint is
its rows of them, :meth:`~Learner.row_state`).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from pimbot_rl.runfiles import CheckpointError

#: what :meth:`Learner.update` is handed to collect another rollout: the policy parameters to
#: act with (``None``: the learner's own), returning the recorded batch
Collect = Callable[[Sequence[torch.Tensor] | None], TensorDictBase]


@dataclass(frozen=True)
class LearnerParts:
    """What the trainer hands :meth:`Learner.build`: the run's config and what every learner shares.

    Attributes:
        cfg: the run's :class:`~pimbot_rl.config.schema.TrainConfig`.
        core: the game core.
        policy: the (per-row) policy, built by the trainer.
        act_transforms: the act-time manipulations of the rollouts.
        learn_transforms: the learn-time manipulations and defences of the loss.
        hparams: the numeric hyperparameters as the rows take them (a float where they agree,
            a per-row tensor where they differ).
        generators: one generator per row, seeded with the row's seed, for its networks.
        device: where the networks live.
    """

    cfg: Any
    core: Any
    policy: Any
    act_transforms: Sequence
    learn_transforms: Sequence
    hparams: dict[str, Any]
    generators: Sequence[torch.Generator]
    device: torch.device


class Learner(abc.ABC):
    """A run's trained networks, their loss and optimisers, and the update of one iteration.

    Subclasses set :attr:`name` and :attr:`row_entries` and implement :meth:`build` and
    :meth:`update`; the state methods work on :meth:`networks` and :meth:`optimizers`.

    Args:
        core: the game core the networks act in.
        policy: the (per-row) policy every agent acts with.
        incentive: the (per-row) incentive network, if the learner gives incentives.
        act_transforms: the act-time manipulations of the rollouts.
        learn_transforms: the learn-time manipulations and defences of the loss.
        loss: the TorchRL loss module.
    """

    #: the ``algorithm.name`` of the learner
    name: ClassVar[str]
    #: the checkpoint entries whose tensors have the row dim first (see :meth:`row_state`)
    row_entries: ClassVar[tuple[str, ...]] = ("policy", "incentive", "opt_incentive", "opt_cost")

    def __init__(self, core, policy, incentive, act_transforms, learn_transforms, loss) -> None:
        self.core = core
        self.policy = policy
        self.incentive = incentive
        self.act_transforms = list(act_transforms)
        self.learn_transforms = list(learn_transforms)
        self.loss = loss

    # ------------------------------------------------------------- building
    @classmethod
    @abc.abstractmethod
    def build(cls, parts: LearnerParts) -> Learner:
        """The learner of ``parts.cfg`` around ``parts.policy`` (the trainer builds the policy: every learner acts with one).

        Invalid settings raise :class:`~pimbot_rl.config.schema.ConfigError`.
        """

    @classmethod
    def iteration_cost(cls, cfg) -> tuple[float, float, float]:
        """``(fixed, per_row, per_job)``: CPU ms of one iteration at two agents, for the packing planner.

        (:func:`pimbot_rl.experiments.packing._cost` scales them with the number of agents and
        the game.) A learner that was not measured gets the cheapest known one's (PG's).
        """
        return 3.0, 0.05, 1.0

    # ------------------------------------------------------------- one iteration
    @abc.abstractmethod
    def update(self, tau: TensorDictBase, collect: Collect) -> dict[str, torch.Tensor]:
        """One iteration from the training rollout ``tau``; returns the (detached) losses to check and log."""

    # ------------------------------------------------------------- state
    def networks(self) -> list[tuple[str, Any]]:
        """``(checkpoint entry, network)`` of every trained network (``None``: the learner has none)."""
        return [("policy", self.policy), ("incentive", self.incentive)]

    def optimizers(self) -> list[tuple[str, torch.optim.Optimizer]]:
        """``(name, optimizer)`` of every optimizer (their states are checkpointed and checked)."""
        return []

    def parameters(self) -> list[torch.Tensor]:
        """Every trained tensor (row dim first)."""
        return [p for _, net in self.networks() if net is not None for p in net.parameter_list()]

    def state_dict(self) -> dict[str, Any]:
        """The checkpoint entries of :attr:`row_entries`: parameters (copied) and optimiser states."""
        out: dict[str, Any] = {
            name: [] if net is None else [p.detach().clone() for p in net.parameter_list()]
            for name, net in self.networks()
        }
        out.update(self._optimizer_states(None, cost=True))
        return out

    def row_state(self, rows: slice, *, cost: bool = True) -> dict[str, Any]:
        """:meth:`state_dict` of the rows ``rows`` alone, in the layout of a learner of those rows.

        ``cost=False``: rows that alone would have no cost-of-giving optimiser (their
        ``cost_coeff`` is 0) get none.
        """
        out: dict[str, Any] = {
            name: [] if net is None else [p.detach()[rows].clone() for p in net.parameter_list()]
            for name, net in self.networks()
        }
        out.update(self._optimizer_states(rows, cost=cost))
        return out

    def _optimizer_states(self, rows: slice | None, *, cost: bool) -> dict[str, Any]:
        """The optimiser entries of the checkpoint (``None`` for a learner without them)."""
        return {"opt_incentive": None, "opt_cost": None}

    def fill_row_states(self, states: list[dict[str, Any]], rows: Sequence[int]) -> list[dict[str, Any]]:
        """The row states of several blocks (a pack's jobs), made of one layout before they are joined.

        ``rows`` is each block's number of rows. Default: as they are.
        """
        return states

    def load_state_dict(self, state: dict[str, Any], source: str) -> None:
        """Load :meth:`state_dict` (to resume); any mismatch raises :class:`CheckpointError`."""
        self.load_parameters(state, source)
        self._load_optimizers(state)

    def _load_optimizers(self, state: dict[str, Any]) -> None:  # noqa: B027 - a learner without optimisers
        """Load the optimiser entries of ``state`` (default: none)."""

    def load_parameters(self, state: dict[str, Any], source: str) -> None:
        """Copy the parameters of ``state`` into the networks (shapes and finiteness checked)."""
        with torch.no_grad():
            for name, net in self.networks():
                params = [] if net is None else net.parameter_list()
                saved = state[name]
                if len(saved) != len(params) or any(
                    not isinstance(s, torch.Tensor) or s.shape != p.shape for s, p in zip(saved, params)
                ):
                    raise CheckpointError(f"{source}: {name} parameters do not match this model")
                if not all(bool(torch.isfinite(s).all()) for s in saved):
                    raise CheckpointError(f"{source}: {name} parameters are not finite (NaN/inf)")
                for p, s in zip(params, saved):
                    p.copy_(s)
