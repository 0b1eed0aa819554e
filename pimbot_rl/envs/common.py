"""The shared machinery of pimbot_rl's batched social-dilemma environments.

Every game is split in two:

* a **core** (:class:`GameCore`): pure tensor functions ``initial_state``, ``observe`` and
  ``step`` over an explicit state dictionary, broadcasting over any batch shape. The cores call
  :mod:`pimbot_rl.envs.rules` for the game rules. Trainers that need the last microsecond (the
  LIO trainer steps thousands of tiny rooms per second) drive a core directly;
* a TorchRL :class:`~torchrl.envs.EnvBase` (:class:`SocialDilemmaEnv`) that owns a batch of core
  states and translates between the core and tensordicts, specs, partial resets and seeding.

Both paths run the same code, so an env and a trainer can never disagree on the dynamics.
"""

from __future__ import annotations

import abc
import operator
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.envs.games import Game

State = dict[str, torch.Tensor]


class StepOutput(NamedTuple):
    """What a core returns for one step (shapes for batch ``*B``)."""

    reward: torch.Tensor
    """``[*B, N]`` float — extrinsic reward."""
    terminated: torch.Tensor
    """``[*B]`` bool — the episode ended by the game's own rule."""
    extras: dict[str, torch.Tensor]
    """Additional per-step outputs, keyed by the names of :meth:`GameCore.extra_specs`."""


class GameCore(abc.ABC):
    """Pure-tensor dynamics of a batched multi-agent game.

    Subclasses set ``n_agents``, ``n_actions``, ``obs_dim``, ``max_steps`` and ``stay_action``
    (the action that means "do nothing", or ``None`` when the game has none).
    """

    n_agents: int
    n_actions: int
    obs_dim: int
    max_steps: int
    stay_action: int | None = None
    #: the game this core plays (its capabilities: action names, stay action, metrics per round)
    game: Game
    #: whether the observations depend on the incentives (Escape Room's running "total given");
    #: if not, a trainer may skip computing incentives while it only needs the moves
    observes_incentive: bool = True

    @abc.abstractmethod
    def initial_state(
        self, batch_shape: torch.Size, device: torch.device, generator: torch.Generator | None
    ) -> State:
        """A fresh state for a batch of episodes. Must contain ``"t"`` (``[*B]`` int64)."""

    @abc.abstractmethod
    def observe(self, state: State) -> torch.Tensor:
        """``[*B, N, obs_dim]`` float observations of ``state``."""

    @abc.abstractmethod
    def step(self, state: State, action: torch.Tensor, incentive: torch.Tensor) -> tuple[State, StepOutput]:
        """Advance every episode by one step (``t`` included) and return the new state."""

    def step_live(
        self, state: State, action: torch.Tensor, incentive: torch.Tensor, live: torch.Tensor
    ) -> tuple[State, StepOutput]:
        """:meth:`step`, for a caller that uses only the episodes where ``live`` (``[*B]`` bool) is true.

        A rollout that records one episode per batch row ignores the steps after an episode
        ended; a core whose steps are costly (the robot room) may then skip simulating those
        rows, and what it returns for them is meaningless. The default is :meth:`step`.
        """
        return self.step(state, action, incentive)

    def reset(
        self,
        state: State | None,
        mask: torch.Tensor | None,
        device: torch.device,
        generator: torch.Generator | None,
        batch_shape: torch.Size,
    ) -> State:
        """Reset the episodes where ``mask`` (``[*B]`` bool) is true; all of them if ``mask`` is None.

        The default draws a fresh state and keeps the old one where ``mask`` is false; cores
        with external state (the pybullet room) override it to touch only the masked episodes.
        """
        return masked_reset(self.initial_state(batch_shape, device, generator), state, mask)

    def extra_specs(self) -> dict[Any, Any]:
        """Specs (unbatched) of the extra outputs, keyed by nested tensordict key."""
        return {}

    def initial_extras(self, state: State) -> dict[Any, torch.Tensor]:
        """Values of the extra outputs at reset."""
        return {}

    def truncated(self, state: State) -> torch.Tensor:
        """``[*B]`` bool — the step limit has been reached."""
        return state["t"] >= self.max_steps


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def masked_reset(fresh: State, state: State | None, mask: torch.Tensor | None) -> State:
    """``fresh`` where ``mask`` (``[*B]`` bool) is true, ``state`` elsewhere; ``fresh`` if either is None.

    The one copy of the partial-reset rule: :meth:`GameCore.reset` applies it to a fresh
    :meth:`~GameCore.initial_state`, the robot room to the abstract part of its state.

    Examples:
        >>> import torch
        >>> old = {"t": torch.tensor([3, 4]), "x": torch.ones(2, 2)}
        >>> new = masked_reset({"t": torch.zeros(2, dtype=torch.int64), "x": torch.zeros(2, 2)}, old,
        ...                    torch.tensor([True, False]))
        >>> new["t"].tolist(), new["x"].tolist()
        ([0, 4], [[0.0, 0.0], [1.0, 1.0]])
    """
    if state is None or mask is None:
        return fresh
    return {k: torch.where(_mask_like(mask, v), fresh[k], v) for k, v in state.items()}


def _mask_like(mask: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    # a shape tuple, not unpacked ints: `view()` with no argument fails for batch_size ()
    return mask.view(mask.shape + (1,) * (value.dim() - mask.dim()))


class SocialDilemmaEnv(EnvBase):
    """A TorchRL environment around a :class:`GameCore` with the pimbot_rl key layout.

    Keys (batch ``*B``, ``N`` agents):

    ==========================================  =========================  ===============
    key                                         shape                      where
    ==========================================  =========================  ===============
    ``("agents", "action")``                    ``[*B, N]`` int64          input (action)
    ``("agents", "incentive")``                 ``[*B, N, N]`` float       input (action)
    ``("agents", "observation")``               ``[*B, N, obs_dim]``       output
    ``("agents", "incentive_received")``        ``[*B, N, 1]``             output
    ``("agents", "incentive_given")``           ``[*B, N, 1]``             output
    ``("agents", "reward")``                    ``[*B, N, 1]``             reward
    ``done`` / ``terminated`` / ``truncated``   ``[*B, 1]`` bool           done
    ``step_count``                              ``[*B, 1]`` int64          output
    ==========================================  =========================  ===============

    plus the core's extras. The incentive is optional in the input: a policy that writes none
    behaves exactly as if it had written zeros. With ``incentives=False`` it is not an action at
    all: ``("agents", "action")`` is the env's one action key (``env.action_key``), as a
    standard TorchRL multi-agent learner (the MAPPO tutorial's ``ProbabilisticActor(spec=
    env.action_spec_unbatched, ...)``) expects, and a policy that writes an incentive is refused.

    Examples:
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> EscapeRoomEnv(2, 1, incentives=False).action_key
        ('agents', 'action')
    """

    batch_locked = True

    def __init__(
        self,
        core: GameCore,
        *,
        batch_size: Sequence[int] | torch.Size | int = (),
        device: torch.device | str = "cpu",
        validate_inputs: bool = True,
        incentives: bool = True,
    ) -> None:
        if isinstance(batch_size, int) and not isinstance(batch_size, bool):
            batch_size = (batch_size,)
        if isinstance(batch_size, (str, bytes, bool)) or not hasattr(batch_size, "__iter__"):
            raise ValueError(f"batch_size must be an int or a sequence of ints, got {batch_size!r}")
        batch_size = tuple(batch_size)
        try:
            if any(isinstance(b, bool) for b in batch_size):
                raise TypeError
            batch_size = tuple(operator.index(b) for b in batch_size)  # ints (numpy/torch ones too)
        except TypeError:
            raise ValueError(f"batch_size must contain only ints, got {batch_size!r}") from None
        batch_size = torch.Size(batch_size)
        if any(b < 1 for b in batch_size):
            raise ValueError(f"batch_size must contain only positive sizes, got {tuple(batch_size)}")
        if not isinstance(validate_inputs, bool):
            raise ValueError(f"validate_inputs must be True or False, got {validate_inputs!r}")
        if not isinstance(incentives, bool):
            raise ValueError(f"incentives must be True or False, got {incentives!r}")
        #: whether agents can give each other incentives (``("agents", "incentive")`` is an action)
        self.incentives = incentives
        super().__init__(batch_size=batch_size, device=device)
        self.core = core
        self.n_agents = core.n_agents
        self.max_steps = core.max_steps
        self.validate_inputs = validate_inputs
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(0)
        self._make_specs()
        self._state: State = core.reset(None, None, self.device, self._generator, self.batch_size)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        n, core = self.n_agents, self.core
        agent_obs: dict[str, Any] = {
            "observation": Unbounded(shape=(n, core.obs_dim), dtype=torch.float32),
            "incentive_received": Unbounded(shape=(n, 1), dtype=torch.float32),
            "incentive_given": Unbounded(shape=(n, 1), dtype=torch.float32),
        }
        root_obs: dict[str, Any] = {
            keys.STEP_COUNT: Unbounded(shape=(1,), dtype=torch.int64),
        }
        for key, spec in core.extra_specs().items():
            if isinstance(key, tuple):
                assert key[0] == keys.AGENTS and len(key) == 2, key
                agent_obs[key[1]] = spec
            else:
                root_obs[key] = spec
        self.full_observation_spec_unbatched = Composite(agents=Composite(agent_obs, shape=(n,)), **root_obs)
        actions: dict[str, Any] = {"action": Categorical(core.n_actions, shape=(n,), dtype=torch.int64)}
        if self.incentives:
            actions["incentive"] = Unbounded(shape=(n, n), dtype=torch.float32)
        self.full_action_spec_unbatched = Composite(agents=Composite(actions, shape=(n,)))
        self.full_reward_spec_unbatched = Composite(
            agents=Composite(reward=Unbounded(shape=(n, 1), dtype=torch.float32), shape=(n,))
        )
        self.full_done_spec_unbatched = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool),
        )

    # ----------------------------------------------------------------- inputs
    def _read_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        action = tensordict.get(keys.ACTION, None)
        expected = (*self.batch_size, self.n_agents)
        if action is None:
            raise KeyError(f"{type(self).__name__}.step needs {keys.ACTION!r} of shape {list(expected)}")
        if self.validate_inputs:
            if tuple(action.shape) != expected:
                raise ValueError(
                    f"{keys.ACTION!r} must have shape {list(expected)} (batch_size + (n_agents,)), "
                    f"got {list(action.shape)}"
                )
            if action.is_floating_point() or action.is_complex() or action.dtype == torch.bool:
                raise ValueError(f"{keys.ACTION!r} must be an integer tensor, got dtype {action.dtype}")
            bad = (action < 0) | (action >= self.core.n_actions)
            if bad.any():
                raise ValueError(
                    f"{keys.ACTION!r} must take values in {{0, ..., {self.core.n_actions - 1}}}, "
                    f"got {sorted(set(action[bad].tolist()))}"
                )
        return action.long()

    def _read_incentive(self, tensordict: TensorDictBase) -> torch.Tensor:
        n = self.n_agents
        expected = (*self.batch_size, n, n)
        incentive = tensordict.get(keys.INCENTIVE, None)
        if incentive is None:
            return torch.zeros(expected, device=self.device)
        if not self.incentives:
            raise ValueError(
                f"this env was made with incentives=False, but the policy wrote {keys.INCENTIVE!r}; "
                "make it with incentives=True (the default) to let agents give incentives"
            )
        if self.validate_inputs:
            if tuple(incentive.shape) != expected:
                raise ValueError(
                    f"{keys.INCENTIVE!r} must have shape {list(expected)} "
                    f"(batch_size + (n_agents, n_agents), row = giver), got {list(incentive.shape)}"
                )
            if not torch.isfinite(incentive).all():
                raise ValueError(f"{keys.INCENTIVE!r} contains NaN or inf")
        return incentive.float()

    # ------------------------------------------------------------- env hooks
    def _output(
        self, obs: torch.Tensor, received: torch.Tensor, given: torch.Tensor, extras: dict[Any, torch.Tensor]
    ) -> TensorDict:
        agents = {
            "observation": obs,
            "incentive_received": received,
            "incentive_given": given,
        }
        root: dict[str, Any] = {keys.STEP_COUNT: self._state["t"].unsqueeze(-1).clone()}
        for key, value in extras.items():
            if isinstance(key, tuple):
                agents[key[1]] = value
            else:
                root[key] = value
        return TensorDict(
            {
                keys.AGENTS: TensorDict(
                    agents, batch_size=(*self.batch_size, self.n_agents), device=self.device
                ),
                **root,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get(keys.RESET, None)
        if mask is not None:
            mask = mask.reshape(self.batch_size)
        self._state = self.core.reset(self._state, mask, self.device, self._generator, self.batch_size)
        zeros = torch.zeros((*self.batch_size, self.n_agents, 1), device=self.device)
        out = self._output(
            self.core.observe(self._state), zeros, zeros.clone(), self.core.initial_extras(self._state)
        )
        done = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.set(keys.DONE, done)
        out.set(keys.TERMINATED, done.clone())
        out.set(keys.TRUNCATED, done.clone())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._read_action(tensordict)
        incentive = self._read_incentive(tensordict)
        self._state, result = self.core.step(self._state, action, incentive)
        out = self._output(
            self.core.observe(self._state),
            rules.incentive_received(incentive),
            rules.incentive_given(incentive),
            result.extras,
        )
        terminated = result.terminated.unsqueeze(-1)
        truncated = self.core.truncated(self._state).unsqueeze(-1) & ~terminated
        out.set((keys.AGENTS, "reward"), result.reward.unsqueeze(-1).float())
        out.set(keys.TERMINATED, terminated)
        out.set(keys.TRUNCATED, truncated)
        out.set(keys.DONE, terminated | truncated)
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._generator.manual_seed(int(seed))

    @property
    def state(self) -> State:
        """The current core state of every episode of the batch (read-only view)."""
        return dict(self._state)

    @property
    def group_map(self) -> dict[str, list[str]]:
        """TorchRL's multi-agent group map: one group, ``"agents"``, of ``agent_0 ... agent_{N-1}``.

        Every per-agent entry lives under that group with the agent dim after the batch dims
        (``("agents", "reward")``: ``[*B, N, 1]``), as TorchRL's ``MarlGroupMapType.ALL_IN_ONE_GROUP``
        lays out a multi-agent env; the names are those of the PettingZoo adapter.

        Examples:
            >>> from pimbot_rl.envs import EscapeRoomEnv
            >>> EscapeRoomEnv(3, 2).group_map
            {'agents': ['agent_0', 'agent_1', 'agent_2']}
        """
        return {keys.AGENTS: [f"agent_{i}" for i in range(self.n_agents)]}
