"""The reward a standard TorchRL learner reads, with the incentives folded in: :class:`IncentiveReward`.

A pimbot_rl env's ``("agents", "reward")`` is the extrinsic reward only; the incentives an
agent received (and gave) this step are separate outputs, ``("agents", "incentive_received")``
and ``("agents", "incentive_given")``. LIO's learners add them up themselves (docs/SCIENCE.md
§3.3: an agent learns from its extrinsic reward plus what it receives; the cost of giving is
the giver's own separate objective). A learner that only reads a reward (TorchRL's PPO, IPPO,
MAPPO, or any script) gets the same view from this transform.
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from pimbot_rl import keys


class IncentiveReward(Transform):
    """``reward_i + received_i`` (``- given_i`` with ``pay=True``) as the reward a learner reads.

    Args:
        pay: also charge each agent what it gave this step (the incentives it sent leave its
            reward, as money would); default ``False``: LIO's inner view, extrinsic + received.

    Keyword Args:
        out_key: where the folded reward goes; default ``("agents", "reward")`` (replacing the
            extrinsic reward in what the learner reads: the env's reward key stays the one key).
            Another key (e.g. ``("agents", "learning_reward")``) keeps the extrinsic reward and
            adds the folded one as an output.
        reward_key, received_key, given_key: the env's keys (pimbot_rl's by default).

    The transform reads only the env's output, so it works in a ``TransformedEnv``, on a
    collector's batch and in a replay buffer alike.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> env = TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(3,)), IncentiveReward())
        >>> env.reward_key
        ('agents', 'reward')
        >>> import torch
        >>> td = env.reset()
        >>> td.set(("agents", "action"), torch.zeros(3, 2, dtype=torch.int64))
        ... # doctest: +ELLIPSIS
        TensorDict(...)
        >>> td.set(("agents", "incentive"), torch.tensor([[0.0, 1.5], [0.0, 0.0]]).expand(3, 2, 2))
        ... # doctest: +ELLIPSIS
        TensorDict(...)
        >>> out = env.step(td)["next"]
        >>> out["agents", "reward"][0].flatten().tolist()  # agent 1 received 1.5 on top of its -1
        [-1.0, 0.5]
    """

    def __init__(
        self,
        pay: bool = False,
        *,
        out_key: NestedKey = keys.REWARD,
        reward_key: NestedKey = keys.REWARD,
        received_key: NestedKey = keys.INCENTIVE_RECEIVED,
        given_key: NestedKey = keys.INCENTIVE_GIVEN,
    ) -> None:
        if not isinstance(pay, bool):
            raise ValueError(f"pay must be True or False, got {pay!r}")
        in_keys: Sequence[NestedKey] = [reward_key, received_key, *([given_key] if pay else [])]
        super().__init__(in_keys=list(in_keys), out_keys=[out_key])
        self.pay = pay
        self.reward_key, self.received_key, self.given_key = reward_key, received_key, given_key
        self.out_key = out_key

    def _fold(self, td: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if td.get(k, None) is None]
        if missing:
            raise KeyError(
                f"IncentiveReward needs {', '.join(map(repr, missing))} in the env's output; it folds "
                "the incentives of a pimbot_rl env (or of an env with those keys: pass reward_key=, "
                "received_key=, given_key=)"
            )
        folded = td.get(self.reward_key) + td.get(self.received_key)
        if self.pay:
            folded = folded - td.get(self.given_key)
        td.set(self.out_key, folded)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._fold(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Fold the incentives of a batch: its ``"next"`` entries if it has them, else its own."""
        nxt = tensordict.get("next", None)
        if nxt is not None:
            self._fold(nxt)
            return tensordict
        return self._fold(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self.out_key != self.reward_key:  # an output of every step, so of the reset too: nothing yet
            spec = self.parent.output_spec["full_reward_spec"][self.reward_key]
            tensordict_reset.set(self.out_key, spec.zero())
        return tensordict_reset

    def transform_output_spec(self, output_spec):
        """A new out key is an observation with the reward's spec; the reward key keeps its spec."""
        if self.out_key != self.reward_key:
            reward_spec = output_spec["full_reward_spec"][self.reward_key]
            output_spec = output_spec.clone()
            output_spec["full_observation_spec"][self.out_key] = reward_spec.clone()
        return output_spec

    def __repr__(self) -> str:
        return f"IncentiveReward(pay={self.pay}, out_key={self.out_key!r})"
