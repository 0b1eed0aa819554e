"""The act step of a LIO team: the one definition every acting path calls.

One step of acting is (DESIGN "One LIO iteration as data", step 1):

1. **sample** every agent's move from its policy;
2. **move manipulations** (act-time transforms that write ``("agents", "action")``, e.g.
   :class:`~pimbot_rl.transforms.BypassPolicy`) turn the sampled move into the executed one;
3. **incentives** are computed on the *executed* joint action;
4. **gift manipulations** (the other act-time transforms, e.g.
   :class:`~pimbot_rl.transforms.FakeIncentive`) rewrite the incentive rows that are sent.

:class:`ActPipeline` runs these four steps on raw tensors. The trainer's rollouts
(:mod:`pimbot_rl.trainers.rollout`), the video/evaluation policy
(:func:`pimbot_rl.trainers.callbacks.seed_policy`) and the public TorchRL policy
(:class:`pimbot_rl.modules.LIOActor`) all call it, and :meth:`ActPipeline.replay` is the
LIO loss's view of step 4 on incentives recomputed from η.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

from pimbot_rl import keys
from pimbot_rl.transforms._base import is_move_transform
from pimbot_rl.transforms.groups import apply_chain

Sampler = Callable[[torch.Tensor], torch.Tensor]
"""``obs [*B, N, D] -> sampled moves [*B, N]`` (int64)."""
Giver = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``(obs [*B, N, D], executed joint action [*B, N]) -> incentives [*B, N, N]`` (row = giver)."""


class ActStep(NamedTuple):
    """What one act step produced."""

    action: torch.Tensor
    """``[*B, N]`` the executed joint action (what the env steps on and what is recorded)."""
    incentive: torch.Tensor
    """``[*B, N, N]`` the incentives actually sent (row = giver)."""
    intended: torch.Tensor | None
    """``[*B, N]`` the sampled moves when a move manipulation rewrote them, else ``None``."""


class ActPipeline:
    """The act step for a fixed list of act-time transforms (split once into moves and gifts).

    Args:
        transforms: act-time transforms, in the order they apply (moves and gifts keep their
            relative order).

    Examples:
        >>> import torch
        >>> from pimbot_rl.transforms import BypassPolicy, FakeIncentive
        >>> act = ActPipeline([FakeIncentive(1, value=5.0), BypassPolicy(0, action=1)])
        >>> obs = torch.zeros(2, 7)
        >>> step = act(obs, sample=lambda o: torch.tensor([0, 2]),
        ...            give=lambda o, a: torch.zeros(2, 2) + a.unsqueeze(-1))  # sees the executed action
        >>> step.action.tolist(), step.intended.tolist(), step.incentive.tolist()
        ([1, 2], [0, 2], [[1.0, 1.0], [5.0, 2.0]])
    """

    def __init__(self, transforms: Sequence = ()) -> None:
        self.transforms = list(transforms)
        self.move = [t for t in self.transforms if is_move_transform(t)]
        self.gift = [t for t in self.transforms if not is_move_transform(t)]

    @property
    def stochastic(self) -> bool:
        """Whether a transform draws random numbers (it must then see every step of a rollout)."""
        return any(getattr(t, "stochastic", False) for t in self.transforms)

    def moves(self, obs: torch.Tensor, sampled: torch.Tensor) -> torch.Tensor:
        """Step 2: the executed joint action (``sampled`` itself when nothing rewrites it)."""
        if not self.move:
            return sampled
        return apply_chain(self.move, {keys.OBSERVATION: obs, keys.ACTION: sampled})[keys.ACTION]

    def gifts(self, obs: torch.Tensor, action: torch.Tensor, incentive: torch.Tensor) -> torch.Tensor:
        """Step 4: the incentives sent, from the incentives computed on the executed ``action``."""
        if not self.gift:
            return incentive
        data = {keys.OBSERVATION: obs, keys.ACTION: action, keys.INCENTIVE: incentive}
        return apply_chain(self.gift, data)[keys.INCENTIVE]

    def __call__(self, obs: torch.Tensor, sample: Sampler, give: Giver | None) -> ActStep:
        """Steps 1-4. ``give=None``: nobody gives (zeros), e.g. the PG baseline."""
        sampled = sample(obs)
        action = self.moves(obs, sampled)
        if give is not None:
            incentive = give(obs, action)
        else:
            n = action.shape[-1]
            incentive = torch.zeros((*action.shape, n), dtype=obs.dtype, device=obs.device)
        incentive = self.gifts(obs, action, incentive)
        return ActStep(action, incentive, None if action is sampled else sampled)

    def replay(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        incentive: torch.Tensor,
        recorded: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Step 4 as the LIO loss sees it: on incentives recomputed from η (with graph).

        ``obs`` / ``action`` are the recorded (executed) step, ``recorded`` the incentives
        actually sent; every gift manipulation re-applies itself through its ``replay`` (a
        constant carries no gradient; random draws are taken from ``recorded``).
        """
        if not self.gift:
            return incentive
        data = {keys.OBSERVATION: obs, keys.ACTION: action, keys.INCENTIVE: incentive}
        return apply_chain(self.gift, data, replay=True, recorded=recorded)[keys.INCENTIVE]


def act_step(obs: torch.Tensor, sample: Sampler, give: Giver | None, transforms: Sequence = ()) -> ActStep:
    """One act step (sample -> move manipulations -> incentives -> gift manipulations).

    A shortcut for ``ActPipeline(transforms)(obs, sample, give)``.
    """
    return ActPipeline(transforms)(obs, sample, give)
