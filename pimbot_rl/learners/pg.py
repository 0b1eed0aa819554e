"""Independent policy gradient (``algorithm=pg``): every agent learns alone from its extrinsic reward.

The baseline of the PIMbot paper: no incentives; each agent's policy takes a plain SGD step of
size ``lr_actor`` on its REINFORCE objective (docs/SCIENCE.md §3.11).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from pimbot_rl import keys
from pimbot_rl.config.schema import ConfigError
from pimbot_rl.learners.base import Collect, Learner, LearnerParts
from pimbot_rl.modules import rows as R
from pimbot_rl.objectives.pg import PGLoss


class PGLearner(Learner):
    """Policies per row and :class:`~pimbot_rl.objectives.PGLoss`, stepped by SGD.

    Examples:
        >>> from pimbot_rl.learners import LEARNERS
        >>> LEARNERS["pg"].name
        'pg'
    """

    name = "pg"

    def __init__(self, core, policy, act_transforms, learn_transforms, loss, lr_actor: R.RowValue) -> None:
        super().__init__(core, policy, None, act_transforms, learn_transforms, loss)
        self.lr_actor = lr_actor

    @classmethod
    def build(cls, parts: LearnerParts) -> PGLearner:
        """:class:`~pimbot_rl.objectives.PGLoss`; an attack that trains an incentive function is refused."""
        cfg, learn_transforms = parts.cfg, parts.learn_transforms
        if any(keys.OUTER_REWARD in tuple(getattr(t, "in_keys", ()) or ()) for t in learn_transforms):
            raise ConfigError(
                f"manipulation={cfg.manipulation['name']}: it trains the adversary's incentive function, "
                f"which algorithm={cfg.algorithm.name} does not have; use algorithm=lio or lio_reference"
            )
        h = parts.hparams
        loss = PGLoss(
            parts.policy,
            gamma=cfg.algorithm.gamma,
            entropy_coeff=h["entropy_coeff"],
            learn_transforms=learn_transforms,
        )
        return cls(parts.core, parts.policy, parts.act_transforms, learn_transforms, loss, h["lr_actor"])

    @classmethod
    def iteration_cost(cls, cfg) -> tuple[float, float, float]:
        """Measured on ER(2,1): 3.3 ms for 1 job × 10 rows, 5.2 for 1 × 50 (one thread)."""
        return 3.0, 0.05, 1.0

    def update(self, tau: TensorDictBase, collect: Collect) -> dict[str, torch.Tensor]:
        """One SGD step of every row's policy on its REINFORCE loss on τ."""
        theta = self.policy.parameter_list()
        out = self.loss(tau)
        grads = torch.autograd.grad(out["loss_actor"], theta)
        with torch.no_grad():
            for p, g in zip(theta, grads):
                p.sub_(R.scale_rows(self.lr_actor, g))
        return {"loss_actor": out["loss_actor"].detach()}
