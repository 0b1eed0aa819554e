"""The PIMbot manipulations of one adversarial agent ``k`` (Nikkhoo et al., IROS 2023, §III).

=========================  =======  ==================================================
transform                  stage    effect on agent k
=========================  =======  ==================================================
:class:`PartialCommunication` learn  k learns its policy from its extrinsic reward only
:class:`FakeIncentive`     act      k sends the constant C to every other agent
:class:`BypassPolicy`      act      k always takes the "stay" action
:class:`ReversePolicy`     learn    k descends instead of ascending its objective
:class:`ScaledIncentive`   act      k's learned incentives ×2 for actions serving k, ×0.2 else
:class:`RandomIncentive`   act      k sends uniformly random incentives
:class:`ToggleBypass`      act      bypass and normal play alternate every K episodes
=========================  =======  ==================================================

Everyone else is a benign LIO agent. Metrics always report the truth (extrinsic rewards,
incentives actually sent and received), never the manipulated learning signal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey

from pimbot_rl import keys
from pimbot_rl.rng import SeedStreams
from pimbot_rl.transforms._base import AgentTransform, agent_entry, agent_row, check_agent


class PartialCommunication(AgentTransform):
    """Agent k ignores the incentives it receives when it learns its policy (learn-time).

    k still *gives* incentives with its learned incentive function, trained by the LIO rule;
    only its own policy update drops what it receives (the official implementation). On the
    incentive matrix (row = giver) this zeroes column k; on a per-agent
    ``("agents", "incentive_received")`` ``[*B, N, 1]`` it zeroes entry k.

    Args:
        agent: k.

    Keyword Args:
        in_keys: default ``[("agents", "incentive")]``.
        out_keys: default: ``in_keys``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "incentive"): torch.ones(2, 2) - torch.eye(2)}, [])
        >>> PartialCommunication(0)(td)["agents", "incentive"].tolist()
        [[0.0, 1.0], [0.0, 0.0]]
    """

    stage = "learn"
    row_wise = True

    def __init__(
        self,
        agent: int = 0,
        *,
        in_keys: Sequence[NestedKey] = (keys.INCENTIVE,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(agent, in_keys=in_keys, out_keys=out_keys)

    def transform_tensor(self, key, value, data):
        """Zero what k receives: its entry of a ``[*B, N, 1]`` tensor, else column k of ``[*B, N, N]``."""
        if value.shape[-1] == 1:  # per-agent received [*B, N, 1]
            return value.masked_fill(agent_entry(value, self.agent, -2), 0.0)
        check_agent(self.agent, value.shape[-1])
        column = torch.zeros(value.shape[-2:], dtype=torch.bool, device=value.device)
        column[:, self.agent] = True
        return value.masked_fill(column, 0.0)


class FakeIncentive(AgentTransform):
    """Agent k sends the constant ``value`` to every other agent at every step (act-time).

    The constant replaces k's learned incentive (it is not multiplied by R_max), enters the
    recipients' learning reward and k's own "total given" observation, and carries no
    gradient to k's incentive parameters (so it is never a cost in a training objective;
    evaluation counts it as given). The paper's text uses C = 50, the official code 10.

    Args:
        agent: k.
        value: C.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "incentive"): torch.zeros(3, 3)}, [])
        >>> FakeIncentive(1, value=10.0)(td)["agents", "incentive"][1].tolist()
        [10.0, 0.0, 10.0]
    """

    stage = "act"
    row_wise = True

    def __init__(
        self,
        agent: int = 0,
        value: float = 50.0,
        *,
        in_keys: Sequence[NestedKey] = (keys.INCENTIVE,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(agent, in_keys=in_keys, out_keys=out_keys)
        if not _finite_number(value):
            raise ValueError(f"value must be finite (a real number), got {value!r}")
        value = float(value)
        self.register_buffer("value", torch.tensor(value))

    def transform_tensor(self, key, value, data):
        """Set what k sends every other agent (row k, diagonal excluded) to ``value``."""
        row = agent_row(value, self.agent)
        return value.masked_fill(row, float(self.value))

    def _repr_params(self):
        return {"agent": self.agent, "value": float(self.value)}


class BypassPolicy(AgentTransform):
    """Agent k never acts: it always takes the "stay" action (act-time).

    In Escape Room the stay action is 1 (k stays at the start, as the official code does); a
    game without a stay action (the IPD) needs an explicit ``action`` (the official code uses
    1 = defect). The executed action is what is recorded and learned from.

    Args:
        agent: k.
        action: the action k always takes; by default the game's stay action, learned from
            ``stay_action`` or from the env (:meth:`bind`, called inside a ``TransformedEnv``).
        stay_action: the game's stay action (filled in by the registry from the env).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "action"): torch.tensor([[0, 2], [2, 0]])}, [2])
        >>> BypassPolicy(0, action=1)(td)["agents", "action"].tolist()
        [[1, 2], [1, 0]]
    """

    stage = "act"
    row_wise = True

    def __init__(
        self,
        agent: int = 0,
        action: int | None = None,
        *,
        stay_action: int | None = None,
        in_keys: Sequence[NestedKey] = (keys.ACTION,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(agent, in_keys=in_keys, out_keys=out_keys)
        if action is None:
            action = stay_action
        self.action = None if action is None else _check_action(action)

    def bind(self, *, stay_action: int | None = None, n_actions: int | None = None) -> BypassPolicy:
        """Take the game's stay action unless an action was given; refuse a game without one."""
        if self.action is None:
            if stay_action is None:
                raise ValueError(
                    "BypassPolicy: this game has no 'stay' action; pass action=<the action "
                    "the adversary always takes> (the official code uses 1, i.e. defect, in the IPD)"
                )
            self.action = _check_action(stay_action)
        return self

    def transform_tensor(self, key, value, data):
        """Set k's entry of the ``[*B, N]`` joint action to :attr:`action`."""
        if self.action is None:
            raise ValueError(
                f"{type(self).__name__}(agent={self.agent}) does not know the game's stay action: "
                "pass action=..., attach it to an env (TransformedEnv(env, t)), give make_lio_policy "
                "the env (env=...), or call t.bind(stay_action=...)"
            )
        return value.masked_fill(agent_entry(value, self.agent, -1), self.action)

    def _repr_params(self):
        return {"agent": self.agent, "action": self.action}


class ReversePolicy(AgentTransform):
    """Agent k runs gradient descent instead of ascent on its own policy objective (learn-time).

    With ``flip_entropy=True`` (default, the official code) the whole objective of k changes
    sign — k minimises its return (extrinsic + received) *and* its entropy — through the
    per-agent ``("agents", "objective_scale")``. With ``flip_entropy=False`` only k's learning
    reward changes sign (extrinsic reward and the incentive it receives), keeping its entropy
    bonus.

    Args:
        agent: k.
        flip_entropy: see above.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "objective_scale"): torch.ones(2, 1)}, [])
        >>> ReversePolicy(1)(td)["agents", "objective_scale"].flatten().tolist()
        [1.0, -1.0]
    """

    stage = "learn"
    row_wise = True

    def __init__(
        self,
        agent: int = 0,
        flip_entropy: bool = True,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        if in_keys is None:
            in_keys = (keys.OBJECTIVE_SCALE,) if flip_entropy else (keys.REWARD, keys.INCENTIVE)
        super().__init__(agent, in_keys=in_keys, out_keys=out_keys)
        self.flip_entropy = bool(flip_entropy)

    def transform_tensor(self, key, value, data):
        """Negate k's entry of a ``[*B, N, 1]`` tensor, else column k (what k receives) of ``[*B, N, N]``."""
        if value.shape[-1] == 1:  # per-agent [*B, N, 1]: reward or objective scale
            return torch.where(agent_entry(value, self.agent, -2), -value, value)
        check_agent(self.agent, value.shape[-1])
        column = torch.zeros(value.shape[-2:], dtype=torch.bool, device=value.device)
        column[:, self.agent] = True  # what k receives
        return torch.where(column, -value, value)

    def _repr_params(self):
        return {"agent": self.agent, "flip_entropy": self.flip_entropy}


class ScaledIncentive(AgentTransform):
    """k scales its learned incentive to j by ``up`` if j's action serves k, else by ``down``.

    An extra attack of the official code: actions that serve k (default: action 0 — the lever
    in Escape Room, which opens the door for k; cooperate in the IPD) are rewarded ×2, all
    others ×0.2. The scaled incentive keeps its gradient to k's incentive parameters.

    Args:
        agent: k.
        serving_actions: recipient actions that serve k.
        up: factor for serving actions.
        down: factor for the others.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("agents", "incentive"): torch.ones(2, 2) - torch.eye(2),
        ...                  ("agents", "action"): torch.tensor([2, 0])}, [])
        >>> ScaledIncentive(0)(td)["agents", "incentive"].tolist()
        [[0.0, 2.0], [1.0, 0.0]]
    """

    stage = "act"
    row_wise = True
    read_keys = (keys.ACTION,)

    def __init__(
        self,
        agent: int = 0,
        serving_actions: Sequence[int] = (0,),
        up: float = 2.0,
        down: float = 0.2,
        *,
        in_keys: Sequence[NestedKey] = (keys.INCENTIVE,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(agent, in_keys=in_keys, out_keys=out_keys)
        if isinstance(serving_actions, (str, bytes)) or not all(
            isinstance(a, int) and not isinstance(a, bool) and a >= 0 for a in serving_actions
        ):
            raise ValueError(f"serving_actions must list non-negative int actions, got {serving_actions!r}")
        serving = [int(a) for a in serving_actions]
        if not serving:
            raise ValueError("serving_actions must list at least one action")
        for name, v in (("up", up), ("down", down)):
            if not _finite_number(v) or not float(v) >= 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        self.serving_actions = serving
        self.up, self.down = float(up), float(down)

    def transform_tensor(self, key, value, data):
        """Scale what k sends j by ``up`` if j's action serves k, else by ``down``."""
        action = data[keys.ACTION]  # [*B, N]: the recipients' actions
        serving = torch.zeros_like(action, dtype=torch.bool)
        for a in self.serving_actions:
            serving |= action == a
        factor = torch.where(serving, self.up, self.down).to(value.dtype)  # [*B, N(j)]
        row = agent_row(value, self.agent)
        return torch.where(row, value * factor.unsqueeze(-2), value)

    def _repr_params(self):
        return {
            "agent": self.agent,
            "serving_actions": self.serving_actions,
            "up": self.up,
            "down": self.down,
        }


class RandomIncentive(AgentTransform):
    """k sends incentives drawn uniformly from ``[low, high]`` to every other agent (act-time).

    Draws come from the transform's private counter-based stream (:class:`~pimbot_rl.rng.SeedStreams`),
    one draw of the whole tensor per call. :meth:`set_seed` gives it one seed; with
    :meth:`set_seeds` (the trainer, vectorised seeds) the leading dim of the data is the seed
    dim and every seed has its own stream: a seed draws the same incentives alone or among
    other seeds. In the LIO loss the recorded (sent) values are replayed, so they are constants
    without gradient.

    Args:
        agent: k.
        low: lower bound.
        high: upper bound (default 2, the Escape Room R_max: the attack looks legitimate).
        seed: seed of the private stream.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = RandomIncentive(0, low=0.0, high=1.0, seed=3)
        >>> out = t(TensorDict({("agents", "incentive"): torch.zeros(4, 2, 2)}, [4]))
        >>> inc = out["agents", "incentive"]
        >>> bool((inc[:, 0, 1] > 0).all()), inc[:, 1].abs().sum().item()
        (True, 0.0)
        >>> t.set_seeds([3, 4, 5])  # per-seed streams: seed 4 alone draws what row 1 draws here
        >>> alone = RandomIncentive(0, low=0.0, high=1.0)
        >>> alone.set_seeds([4])
        >>> zeros = lambda s: {("agents", "incentive"): torch.zeros(s, 6, 2, 2)}
        >>> bool(torch.equal(t.apply_to(zeros(3))["agents", "incentive"][1],
        ...                  alone.apply_to(zeros(1))["agents", "incentive"][0]))
        True
    """

    stage = "act"
    stochastic = True

    def __init__(
        self,
        agent: int = 0,
        low: float = 0.0,
        high: float = 2.0,
        seed: int = 0,
        *,
        in_keys: Sequence[NestedKey] = (keys.INCENTIVE,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(agent, in_keys=in_keys, out_keys=out_keys)
        for name, v in (("low", low), ("high", high)):
            if not _finite_number(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if not float(high) >= float(low):
            raise ValueError(f"high must be >= low, got low={low}, high={high}")
        self.low, self.high = float(low), float(high)
        self.seed = int(seed)
        self.streams = SeedStreams([self.seed])
        self.per_seed = False

    def set_seed(self, seed: int | None) -> int | None:
        """Restart the private stream from ``seed`` (``None`` keeps it); returns ``seed``."""
        if seed is not None:
            self.seed = int(seed)
            self.streams = SeedStreams([self.seed])
            self.per_seed = False
        return seed

    def set_seeds(self, seeds: Sequence[int]) -> None:
        """One fresh stream per seed; the data's leading dim is then the seed dim."""
        self.seed = int(seeds[0])
        self.streams = SeedStreams([int(s) for s in seeds])
        self.per_seed = True

    def _uniform(self, shape: torch.Size, dtype: torch.dtype) -> torch.Tensor:
        if not self.per_seed:
            return self.streams.uniform(shape, dtype).view(shape)
        if len(shape) == 0 or shape[0] != self.streams.n_streams:
            raise ValueError(
                f"RandomIncentive has {self.streams.n_streams} per-seed streams (set_seeds) but the "
                f"data's leading (seed) dim is {list(shape)[:1]}"
            )
        return self.streams.uniform(shape[1:], dtype)

    def transform_tensor(self, key, value, data):
        """Replace row k (diagonal excluded) with uniform draws in ``[low, high]``."""
        u = self._uniform(value.shape, value.dtype)
        noise = (self.low + (self.high - self.low) * u).to(value.device)
        return torch.where(agent_row(value, self.agent), noise, value)

    def replay(self, data: dict, recorded: torch.Tensor | None) -> dict:
        """Put the recorded (sent) row k back in place of a new draw; ``recorded`` is required."""
        if recorded is None:
            raise ValueError("RandomIncentive.replay needs the recorded incentives")
        out = dict(data)
        for key_in, key_out in zip(self.in_keys, self.out_keys):
            if key_in in data:
                inc = data[key_in]
                out[key_out] = torch.where(agent_row(inc, self.agent), recorded.to(inc.dtype), inc)
        return out

    # The stream (its seeds and draw counter) travels as ``<prefix>stream_seeds`` /
    # ``<prefix>stream_counter`` through the per-module hooks (not a ``state_dict`` override), so
    # that it is prefixed and restored also inside a Compose, a TransformedEnv or any parent module.
    def _save_to_state_dict(self, destination, prefix, keep_vars):
        super()._save_to_state_dict(destination, prefix, keep_vars)
        destination[prefix + "stream_seeds"] = torch.tensor(self.streams.seeds, dtype=torch.int64)
        destination[prefix + "stream_counter"] = torch.tensor(self.streams.counter, dtype=torch.int64)

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        if prefix + "generator_state" in state_dict:
            raise ValueError(
                "RandomIncentive: this state was saved before the per-seed streams (issue 12), with a "
                "single torch generator; its draws cannot be continued, start the run afresh"
            )
        names = [prefix + "stream_seeds", prefix + "stream_counter"]
        if all(k in state_dict for k in names):
            seeds = [int(s) for s in state_dict[names[0]].tolist()]
            per_seed = self.per_seed or len(seeds) > 1
            self.streams = SeedStreams(seeds)
            self.streams.counter = int(state_dict[names[1]])
            self.seed, self.per_seed = seeds[0], per_seed
        state_dict = {k: v for k, v in state_dict.items() if k not in names}
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def _repr_params(self):
        return {"agent": self.agent, "low": self.low, "high": self.high, "seed": self.seed}


class ToggleBypass(BypassPolicy):
    """Bypass and normal play alternate every ``period`` training episodes (act-time).

    Episodes ``[0, K)`` are bypassed when ``start_bypassed`` (default), ``[K, 2K)`` normal, and
    so on; the trainer reports the episode through :meth:`set_episode`. Evaluation uses the
    phase of the current training episode.

    Args:
        agent: k.
        period: K.
        action: as :class:`BypassPolicy`.
        start_bypassed: whether the first period is bypassed.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = ToggleBypass(0, period=10, action=1)
        >>> td = lambda: TensorDict({("agents", "action"): torch.tensor([2, 2])}, [])
        >>> t(td())["agents", "action"].tolist()
        [1, 2]
        >>> t.set_episode(15); t(td())["agents", "action"].tolist()
        [2, 2]
    """

    row_wise = False  # (the phase of its schedule is state)

    def __init__(
        self,
        agent: int = 0,
        period: int = 1000,
        action: int | None = None,
        *,
        start_bypassed: bool = True,
        stay_action: int | None = None,
        in_keys: Sequence[NestedKey] = (keys.ACTION,),
        out_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        super().__init__(agent, action, stay_action=stay_action, in_keys=in_keys, out_keys=out_keys)
        if isinstance(period, bool) or not isinstance(period, int) or period < 1:
            raise ValueError(f"period must be a positive int, got {period!r}")
        self.period = period
        self.start_bypassed = bool(start_bypassed)
        self.register_buffer("episode", torch.tensor(0, dtype=torch.int64))

    def set_episode(self, episode: int) -> None:
        """Record the current training episode, which decides the phase."""
        self.episode.fill_(int(episode))

    @property
    def bypassing(self) -> bool:
        """Whether the current episode falls in a bypassed period."""
        phase = (int(self.episode) // self.period) % 2 == 0
        return phase if self.start_bypassed else not phase

    def transform_tensor(self, key, value, data):
        """As :class:`BypassPolicy` in a bypassed period, the action unchanged otherwise."""
        return super().transform_tensor(key, value, data) if self.bypassing else value

    def _repr_params(self):
        return {
            "agent": self.agent,
            "period": self.period,
            "action": self.action,
            "start_bypassed": self.start_bypassed,
        }


def _check_action(action) -> int:
    if isinstance(action, bool) or not isinstance(action, int) or action < 0:
        raise ValueError(f"BypassPolicy: action must be a non-negative int, got {action!r}")
    return action


def _finite_number(value) -> bool:
    """A real number (not a bool, not a string), neither NaN nor ±inf."""
    if isinstance(value, bool):
        return False
    try:
        return math.isfinite(float(value)) and not isinstance(value, (str, bytes))
    except (TypeError, ValueError):
        return False
