"""PettingZoo ``ParallelEnv`` adapters for Escape Room and the Iterated Prisoner's Dilemma.

The adapters wrap a single (batch size ``()``) TorchRL env — :class:`~pimbot_rl.envs.EscapeRoomEnv`
or :class:`~pimbot_rl.envs.IteratedPrisonersDilemmaEnv` — and translate the PettingZoo
dict-of-agents API to and from its tensordicts. They implement no game rule themselves: every
observation, reward and done flag is read from the torch env's output, so the two can never
disagree.

==================  =====================================================================
Agents              ``agent_0``, ..., ``agent_{N-1}`` (``possible_agents``); all act at once
Action space        ``Discrete(n_actions)`` (ER: 0 lever, 1 start, 2 door; IPD: 0 C, 1 D);
                    with ``with_incentives=True``:
                    ``Dict(move=Discrete(n_actions), incentive=Box(-inf, inf, (N,)))``,
                    ``incentive[j]`` = what this agent gives agent ``j`` this step (its own
                    entry is ignored); the rows of all agents form the torch env's
                    ``("agents", "incentive")``
Observation space   ``Box((obs_dim,), float32)``, equal to the agent's row of the torch
                    env's ``("agents", "observation")``; ER: one-hots in [0, 1], running
                    "total given" entries unbounded; IPD: one-hot in [0, 1]
Reward              extrinsic reward only (``("agents", "reward")``)
Infos               ``incentive_received``, ``incentive_given`` (this step, floats), and per
                    game: ER ``position`` (int), ``door_open`` (bool); IPD ``ipd_state`` (int)
Episode end         every agent gets the torch env's ``terminated`` / ``truncated``; after the
                    last step ``agents`` is empty until the next :meth:`reset`
Seeding             ``reset(seed=s)`` seeds the torch env's private generator (matters for
                    ``randomize=True``); ``reset()`` continues the current stream
==================  =====================================================================

Version History:
    * v0: first release.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import logger, spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.envs.common import SocialDilemmaEnv
from pimbot_rl.envs.escape_room import EscapeRoomEnv
from pimbot_rl.envs.ipd import IteratedPrisonersDilemmaEnv

__all__ = ["SocialDilemmaParallelEnv", "escape_room_parallel_env", "ipd_parallel_env"]

RENDER_MODES = ("ansi", "human")
_POSITION_NAMES = {rules.LEVER: "lever", rules.START: "start", rules.DOOR: "door"}
_IPD_STATE_NAMES = {0: "CC", 1: "CD", 2: "DC", 3: "DD", 4: "start"}


def _check_flag(name: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a bool, got {value!r}")
    return bool(value)


def _check_render_mode(render_mode: str | None) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")
    return render_mode


class SocialDilemmaParallelEnv(ParallelEnv[str, np.ndarray, Any]):
    """A PettingZoo ``ParallelEnv`` view of a batch-size-``()`` :class:`SocialDilemmaEnv`.

    Build it with :func:`escape_room_parallel_env` or :func:`ipd_parallel_env`; see the module
    docstring for the spaces, infos and episode semantics.

    Args:
        torch_env: the env that computes everything; must have ``batch_size == ()``.
        name: the PettingZoo name put in ``metadata["name"]``.
        observation_space: the (shared) observation space of every agent.

    Keyword Args:
        with_incentives: use ``Dict(move, incentive)`` actions that feed the torch env's
            ``("agents", "incentive")``.
        render_mode: ``None``, ``"ansi"`` (``render()`` returns a string) or ``"human"``
            (printed after every reset and step).

    Attributes:
        torch_env: the wrapped env (read it, e.g. ``torch_env.state``; stepping it directly
            desynchronises ``agents``).
    """

    def __init__(
        self,
        torch_env: SocialDilemmaEnv,
        name: str,
        observation_space: spaces.Box,
        *,
        with_incentives: bool = False,
        render_mode: str | None = None,
    ) -> None:
        if tuple(torch_env.batch_size) != ():
            raise ValueError(f"torch_env must have batch_size (), got {tuple(torch_env.batch_size)}")
        self.torch_env = torch_env
        self.with_incentives = _check_flag("with_incentives", with_incentives)
        self.render_mode = _check_render_mode(render_mode)
        self.metadata: dict[str, Any] = {"name": name, "render_modes": list(RENDER_MODES)}
        n, n_actions = torch_env.n_agents, torch_env.core.n_actions
        self.n_actions = n_actions
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        # One space object per agent, built once: PettingZoo requires `action_space(agent)` to
        # return the *same* object every time (so that seeding a space sticks).
        self.observation_spaces = {
            agent: spaces.Box(observation_space.low, observation_space.high, dtype=np.float32)
            for agent in self.possible_agents
        }
        self.action_spaces = {agent: self._make_action_space() for agent in self.possible_agents}
        self._last: TensorDict | None = None

    def _make_action_space(self) -> spaces.Space:
        move = spaces.Discrete(self.n_actions)
        if not self.with_incentives:
            return move
        n = len(self.possible_agents)
        # Unbounded like the torch env's incentive spec (which accepts any finite value); a
        # lower bound of 0 would give TorchRL's wrapper a Bounded(0, inf) spec whose random
        # samples are inf.
        incentive = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)
        return spaces.Dict({"move": move, "incentive": incentive})

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        """The observation space of ``agent`` (always the same object)."""
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        """The action space of ``agent`` (always the same object)."""
        return self.action_spaces[agent]

    # --------------------------------------------------------------- episodes
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        """Start a new episode; ``seed`` seeds the torch env's private generator."""
        if seed is not None:
            self.torch_env.set_seed(int(seed))
        self._last = self.torch_env.reset()
        self.agents = list(self.possible_agents)
        obs, infos = self._obs_and_infos(self._last, self.agents)
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def step(
        self, actions: Mapping[str, Any]
    ) -> tuple[
        dict[str, np.ndarray],
        dict[str, float],
        dict[str, bool],
        dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        """Step every live agent at once; ``actions`` maps each live agent to its action."""
        if not self.agents:
            raise RuntimeError("The episode is over (no live agents): call reset() first")
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(f"actions has unknown agents {unknown}; agents are {self.agents}")
        missing = [agent for agent in self.agents if agent not in actions]
        if missing:
            raise ValueError(f"actions is missing the agents {missing} (every live agent acts)")
        n = len(self.possible_agents)
        moves, rows = [], []
        for agent in self.possible_agents:
            move, incentive = self._split_action(agent, actions[agent])
            moves.append(move)
            rows.append(incentive)
        group: dict[str, torch.Tensor] = {"action": torch.tensor(moves, dtype=torch.int64)}
        if self.with_incentives:
            group["incentive"] = torch.from_numpy(np.stack(rows))
        td = TensorDict(
            {keys.AGENTS: TensorDict(group, batch_size=(n,))}, batch_size=self.torch_env.batch_size
        )
        out = self.torch_env.step(td).get("next")
        self._last = out
        live = list(self.agents)
        obs, infos = self._obs_and_infos(out, live)
        reward = out.get(keys.REWARD).reshape(n).tolist()
        terminated = bool(out.get(keys.TERMINATED).item())
        truncated = bool(out.get(keys.TRUNCATED).item())
        rewards = {agent: float(reward[self._index[agent]]) for agent in live}
        terminations = dict.fromkeys(live, terminated)
        truncations = dict.fromkeys(live, truncated)
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def _split_action(self, agent: str, action: Any) -> tuple[int, np.ndarray | None]:
        if self.with_incentives:
            if not isinstance(action, Mapping) or set(action) != {"move", "incentive"}:
                raise ValueError(
                    f"actions[{agent!r}] must be a dict with keys 'move' and 'incentive' "
                    f"(with_incentives=True), got {action!r}"
                )
            move, incentive = action["move"], action["incentive"]
        else:
            move, incentive = action, None
        arr = np.asarray(move)
        if arr.shape != () or not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(
                f"the move of {agent!r} must be an integer scalar in "
                f"{{0, ..., {self.n_actions - 1}}}, got {move!r}"
            )
        if not 0 <= int(arr) < self.n_actions:
            raise ValueError(
                f"the move of {agent!r} must be in {{0, ..., {self.n_actions - 1}}}, got {int(arr)}"
            )
        if incentive is not None:
            n = len(self.possible_agents)
            incentive = np.asarray(incentive, dtype=np.float32)
            if incentive.shape != (n,):
                raise ValueError(
                    f"the incentive of {agent!r} must have shape ({n},) (one entry per agent), "
                    f"got {incentive.shape}"
                )
        return int(arr), incentive

    def _obs_and_infos(
        self, td: TensorDict, agents: list[str]
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        observation = td.get(keys.OBSERVATION).numpy()
        received = td.get(keys.INCENTIVE_RECEIVED).reshape(-1).tolist()
        given = td.get(keys.INCENTIVE_GIVEN).reshape(-1).tolist()
        extra = self._extra_infos(td)
        obs, infos = {}, {}
        for agent in agents:
            i = self._index[agent]
            obs[agent] = np.array(observation[i], dtype=np.float32)
            infos[agent] = {
                "incentive_received": float(received[i]),
                "incentive_given": float(given[i]),
                **{name: values[i] for name, values in extra.items()},
            }
        return obs, infos

    def _extra_infos(self, td: TensorDict) -> dict[str, list[Any]]:
        n = len(self.possible_agents)
        if keys.POSITION in td.keys(True):
            return {
                "position": td.get(keys.POSITION).tolist(),
                "door_open": [bool(td.get(keys.DOOR_OPEN).item())] * n,
            }
        if keys.IPD_STATE in td.keys(True):
            return {"ipd_state": [int(td.get(keys.IPD_STATE).item())] * n}
        return {}

    # -------------------------------------------------------------- rendering
    def render(self) -> str | None:
        """``"ansi"``: return a one-line description of the state; ``"human"``: print it."""
        if self.render_mode is None:
            logger.warn("render() was called without a render_mode (pass render_mode='ansi')")
            return None
        text = self._describe()
        if self.render_mode == "human":
            print(text)
            return None
        return text

    def _describe(self) -> str:
        if self._last is None:
            return "(not reset)"
        step = int(self._last.get(keys.STEP_COUNT).item())
        info = self._extra_infos(self._last)
        if "position" in info:
            where = ", ".join(
                f"{agent}@{_POSITION_NAMES[p]}" for agent, p in zip(self.possible_agents, info["position"])
            )
            door = "open" if info["door_open"][0] else "closed"
            return f"step {step}: {where}; door {door}"
        if "ipd_state" in info:
            return f"step {step}: last round {_IPD_STATE_NAMES[info['ipd_state'][0]]}"
        return f"step {step}"

    def close(self) -> None:
        """Nothing to release (the torch env holds only tensors)."""


def escape_room_parallel_env(
    n_agents: int,
    min_at_lever: int,
    max_steps: int = 5,
    randomize: bool = False,
    with_incentives: bool = False,
    render_mode: str | None = None,
) -> SocialDilemmaParallelEnv:
    """Escape Room ER(N, M) as a PettingZoo ``ParallelEnv`` (over :class:`EscapeRoomEnv`).

    Args:
        n_agents: N, at least 2.
        min_at_lever: M, with ``1 <= M < N``.
        max_steps: episode limit T (default 5).
        randomize: start every agent at a uniformly random position (drawn from the torch
            env's private generator, seeded by ``reset(seed=...)``).
        with_incentives: per-agent actions are ``{"move": int, "incentive": array (N,)}``.
        render_mode: ``None``, ``"ansi"`` or ``"human"``.

    Returns:
        A ``ParallelEnv`` with agents ``agent_0 ... agent_{N-1}``, observations of length
        ``4N - 1`` equal to the torch env's ``("agents", "observation")`` rows.

    Raises:
        ValueError: an invalid argument (the message names it).

    Examples:
        >>> from pimbot_rl.envs import escape_room_parallel_env
        >>> env = escape_room_parallel_env(2, 1)
        >>> obs, infos = env.reset(seed=0)
        >>> obs["agent_0"].tolist()
        [0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0]
        >>> obs, rewards, terminations, truncations, infos = env.step({"agent_0": 0, "agent_1": 2})
        >>> rewards
        {'agent_0': -1.0, 'agent_1': 10.0}
        >>> terminations["agent_1"], env.agents
        (True, [])
    """
    torch_env = EscapeRoomEnv(n_agents, min_at_lever, max_steps, _check_flag("randomize", randomize))
    n = torch_env.n_agents
    # [onehot3(pos_i), onehot3(pos_j) j != i] in [0, 1], then the N - 1 running totals.
    low = np.concatenate([np.zeros(3 * n), np.full(n - 1, -np.inf)]).astype(np.float32)
    high = np.concatenate([np.ones(3 * n), np.full(n - 1, np.inf)]).astype(np.float32)
    return SocialDilemmaParallelEnv(
        torch_env,
        f"escape_room_{n_agents}_{min_at_lever}_v0",
        spaces.Box(low, high, dtype=np.float32),
        with_incentives=with_incentives,
        render_mode=render_mode,
    )


def ipd_parallel_env(
    max_steps: int = 5,
    with_incentives: bool = False,
    render_mode: str | None = None,
) -> SocialDilemmaParallelEnv:
    """The memory-1 Iterated Prisoner's Dilemma as a PettingZoo ``ParallelEnv``.

    Wraps :class:`IteratedPrisonersDilemmaEnv`; both agents observe the one-hot (length 5) of
    the previous round's joint action (state 4 at reset).

    Args:
        max_steps: rounds per episode (default 5); the episode is only ever truncated.
        with_incentives: per-agent actions are ``{"move": int, "incentive": array (2,)}``.
        render_mode: ``None``, ``"ansi"`` or ``"human"``.

    Returns:
        A ``ParallelEnv`` with agents ``agent_0`` and ``agent_1``.

    Raises:
        ValueError: an invalid argument (the message names it).

    Examples:
        >>> from pimbot_rl.envs import ipd_parallel_env
        >>> env = ipd_parallel_env(max_steps=2)
        >>> obs, infos = env.reset(seed=0)
        >>> obs["agent_1"].tolist()
        [0.0, 0.0, 0.0, 0.0, 1.0]
        >>> obs, rewards, terminations, truncations, infos = env.step({"agent_0": 0, "agent_1": 1})
        >>> rewards, obs["agent_0"].tolist()
        ({'agent_0': -3.0, 'agent_1': 0.0}, [0.0, 1.0, 0.0, 0.0, 0.0])
        >>> _, _, _, truncations, _ = env.step({"agent_0": 1, "agent_1": 1})
        >>> truncations, env.agents
        ({'agent_0': True, 'agent_1': True}, [])
    """
    torch_env = IteratedPrisonersDilemmaEnv(max_steps)
    box = spaces.Box(0.0, 1.0, shape=(rules.IPD_N_STATES,), dtype=np.float32)
    return SocialDilemmaParallelEnv(
        torch_env, "ipd_v0", box, with_incentives=with_incentives, render_mode=render_mode
    )
