"""LIO (Yang et al. 2020): agents that learn to incentivize each other; ``algorithm=lio`` and ``lio_reference``.

One learner, two presets: ``lio`` is the paper's per-giver incentive update, ``lio_reference``
the reference code's coupled update (docs/SCIENCE.md §3.8–3.9); they differ in their settings,
not in code. One iteration (§3.2): the differentiable lookahead θ̂ on τ, a rollout τ̂ with θ̂,
the incentive optimisers on τ and τ̂, then θ ← θ̂.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from pimbot_rl.config.schema import ConfigError
from pimbot_rl.learners.base import Collect, Learner, LearnerParts
from pimbot_rl.modules.lio import IncentiveNet
from pimbot_rl.objectives.lio import LIOLoss
from pimbot_rl.objectives.updates import IncentiveUpdater


class LIOLearner(Learner):
    """Policies and incentive functions per row, :class:`~pimbot_rl.objectives.LIOLoss` and its Adams.

    Examples:
        >>> import torch
        >>> from pimbot_rl.learners import LEARNERS
        >>> LEARNERS["lio"].name, LEARNERS["lio"].row_entries[:2]
        ('lio', ('policy', 'incentive'))
    """

    name = "lio"

    def __init__(self, core, policy, incentive, act_transforms, learn_transforms, loss, updater) -> None:
        super().__init__(core, policy, incentive, act_transforms, learn_transforms, loss)
        self.updater: IncentiveUpdater = updater

    @classmethod
    def build(cls, parts: LearnerParts) -> LIOLearner:
        """The incentive networks, :class:`~pimbot_rl.objectives.LIOLoss` and its incentive Adams."""
        cfg, core, policy = parts.cfg, parts.core, parts.policy
        act_transforms, learn_transforms = parts.act_transforms, parts.learn_transforms
        a, h = cfg.algorithm, parts.hparams
        incentive = IncentiveNet(
            core.obs_dim,
            core.n_actions,
            core.n_agents,
            a.incentive_hidden,
            h["r_max"],
            tuple(policy.param_shape),
            generators=list(parts.generators),
        ).to(parts.device)
        try:
            loss = LIOLoss(
                policy,
                incentive,
                lookahead_lr=h["lr_actor"],
                gamma=a.gamma,
                entropy_coeff=h["entropy_coeff"],
                cost_coeff=h["cost_coeff"],
                act_transforms=act_transforms,
                learn_transforms=learn_transforms,
                lookahead_models_adversary=a.lookahead_models_adversary,
                separate_givers=a.separate_givers,
                lookahead_mode=cfg.resolved_lookahead_mode,
                incentive_update=a.incentive_update,
                outer_epsilon=a.outer_epsilon,
                cost_units=a.cost_units,
            )
        except ValueError as err:  # pragma: no cover - the config's validation comes first
            raise ConfigError(f"algorithm: {err}") from None
        loss.diagnostics = False
        updater = IncentiveUpdater(
            loss, lr_incentive=h["lr_incentive"], lr_cost=h["lr_cost"], adam_eps_style=a.adam_eps_style
        )
        return cls(core, policy, incentive, act_transforms, learn_transforms, loss, updater)

    @classmethod
    def iteration_cost(cls, cfg) -> tuple[float, float, float]:
        """Measured on the lio grid's packs (:func:`pimbot_rl.experiments.packing._cost`).

        The coupled update of ``lio_reference`` at N > 2 (N sequential ``create_graph``
        lookaheads) counts 2.3×.
        """
        fixed, per_row, per_job = 9.4, 0.068, 1.5
        if cfg.algorithm.incentive_update == "coupled" and cfg.env.n_agents > 2:
            fixed, per_row, per_job = 2.3 * fixed, 2.3 * per_row, 2.3 * per_job
        return fixed, per_row, per_job

    def update(self, tau: TensorDictBase, collect: Collect) -> dict[str, torch.Tensor]:
        """Lookahead on τ, τ̂ with θ̂, the incentive optimisers, θ ← θ̂ (docs/SCIENCE.md §3.2)."""
        la = self.loss.lookahead(tau, differentiable=self.updater.needs_differentiable_lookahead)
        tau_hat = collect(la.next_params)
        losses = self.updater.step(tau, tau_hat, la)
        self.loss.apply_update(la)
        return {"loss_actor": -la.objective.detach().sum(), **losses}

    def optimizers(self) -> list[tuple[str, torch.optim.Optimizer]]:
        """The incentive and cost-of-giving Adams (one each, or one per giver under the coupled rule)."""
        return self.updater.optimizers()

    def _optimizer_states(self, rows: slice | None, *, cost: bool) -> dict[str, Any]:
        return self.updater.state_dict(rows, cost=cost)

    def _load_optimizers(self, state: dict[str, Any]) -> None:
        self.updater.load_state_dict(state)

    def fill_row_states(self, states: list[dict[str, Any]], rows: Sequence[int]) -> list[dict[str, Any]]:
        """A block without a cost optimiser (``cost_coeff`` 0) gets zero moments in the pack's.

        Its rows of the pack's cost optimisers get zero gradients, so their moments are zero
        whatever the step count (which all blocks at one episode share).
        """
        if not self.updater.opt_cost:
            return states
        has = [bool(s.get("opt_cost")) for s in states]
        if all(has) or not any(has):
            return states
        template = states[has.index(True)]["opt_cost"]
        return [
            s if ok else {**s, "opt_cost": _zero_rows(template, n)} for s, ok, n in zip(states, has, rows)
        ]


def _zero_rows(obj: Any, n: int) -> Any:
    """``obj`` (nested dicts/lists of an optimiser state) with every tensor of dim >= 1 as ``n`` zero rows."""
    if isinstance(obj, torch.Tensor):
        return obj.new_zeros((n, *obj.shape[1:])) if obj.dim() >= 1 else obj.clone()
    if isinstance(obj, dict):
        return {k: _zero_rows(v, n) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_zero_rows(v, n) for v in obj)
    return obj
