"""The memory-1 Iterated Prisoner's Dilemma of LOLA (Foerster et al., 2018), as used by LIO.

=====================  ==========================================================
Agents                 2, in one group ``"agents"``
Actions                ``("agents", "action")`` Categorical(2) ``[*B, 2]``:
                       0 = cooperate, 1 = defect
Incentives (input)     ``("agents", "incentive")`` ``[*B, 2, 2]`` (row = giver, optional)
Observation            ``("agents", "observation")`` ``[*B, 2, 5]``: one-hot of the state,
                       the same for both agents; state 4 at reset, afterwards
                       ``2 * a_0 + a_1`` of the previous step
Reward                 ``("agents", "reward")`` ``[*B, 2, 1]``:
                       CC (-1, -1), CD (-3, 0), DC (0, -3), DD (-2, -2)
Episode end            truncated at ``max_steps`` (default 5); never terminated
Extras                 ``ipd_state`` ``[*B, 1]``, ``("agents", "incentive_received" |
                       "incentive_given")`` ``[*B, 2, 1]``, ``step_count`` ``[*B, 1]``
=====================  ==========================================================

LIO reports IPD rewards *per step* (episode sum / T); the trainer's metrics do the same.

Version History:
    * v0: first release, matches the LOLA reference ``IPD`` environment.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.data import Categorical

from pimbot_rl import keys
from pimbot_rl.envs import rules
from pimbot_rl.envs.common import GameCore, SocialDilemmaEnv, State, StepOutput, _check_int
from pimbot_rl.envs.games import IPD


class IPDCore(GameCore):
    """Pure-tensor dynamics of the memory-1 IPD. State: ``state`` ``[*B]`` int64, ``t`` ``[*B]``.

    Examples:
        >>> import torch
        >>> core = IPDCore()
        >>> s = core.initial_state(torch.Size([]), torch.device("cpu"), None)
        >>> s, out = core.step(s, torch.tensor([0, 1]), torch.zeros(2, 2))
        >>> out.reward.tolist(), int(s["state"])
        ([-3.0, 0.0], 1)
    """

    n_agents = 2
    n_actions = 2
    obs_dim = rules.IPD_N_STATES
    game = IPD
    stay_action = IPD.stay_action  # the IPD has no "do nothing" move
    observes_incentive = False

    def __init__(self, max_steps: int = 5):
        self.max_steps = _check_int("max_steps", max_steps, 1)

    def initial_state(self, batch_shape, device, generator) -> State:
        """Every game in the initial memory-1 state (no previous round)."""
        return {
            "state": torch.full(batch_shape, rules.IPD_INITIAL_STATE, dtype=torch.int64, device=device),
            "t": torch.zeros(batch_shape, dtype=torch.int64, device=device),
        }

    def observe(self, state: State) -> torch.Tensor:
        """``[*B, 2, 5]`` one-hot of the memory-1 state, the same for both agents."""
        return rules.ipd_observation(state["state"], self.n_agents)

    def step(self, state: State, action: torch.Tensor, incentive: torch.Tensor):
        """Play one round: payoffs of the joint action, which becomes the new state; never terminates."""
        reward, new = rules.ipd_step(action)
        new_state = {"state": new, "t": state["t"] + 1}
        terminated = torch.zeros(new.shape, dtype=torch.bool, device=new.device)
        return new_state, StepOutput(reward, terminated, {keys.IPD_STATE: new.unsqueeze(-1)})

    def extra_specs(self) -> dict:
        """Spec of ``ipd_state``, the memory-1 state."""
        return {keys.IPD_STATE: Categorical(rules.IPD_N_STATES, shape=(1,), dtype=torch.int64)}

    def initial_extras(self, state: State) -> dict:
        """``ipd_state`` of a fresh state."""
        return {keys.IPD_STATE: state["state"].unsqueeze(-1).clone()}


class IteratedPrisonersDilemmaEnv(SocialDilemmaEnv):
    """Batched memory-1 Iterated Prisoner's Dilemma as a TorchRL environment (docs/SCIENCE.md §2).

    Args:
        max_steps: rounds per episode (default 5).
        batch_size: any batch shape; all games are stepped together in pure torch.
        device: torch device.

    Keyword Args:
        validate_inputs: check actions and incentives on every step (default ``True``).
        incentives: whether agents can give incentives; ``False`` removes ``("agents", "incentive")``
            from the action spec (one action key, for standard TorchRL learners).

    Examples:
        >>> import torch
        >>> from pimbot_rl.envs import IteratedPrisonersDilemmaEnv
        >>> env = IteratedPrisonersDilemmaEnv(batch_size=(3,))
        >>> td = env.reset()
        >>> td["agents", "observation"][0, 0].tolist()
        [0.0, 0.0, 0.0, 0.0, 1.0]
        >>> td["agents", "action"] = torch.tensor([[1, 1]] * 3)
        >>> env.step(td)["next", "agents", "reward"][0].flatten().tolist()
        [-2.0, -2.0]
    """

    core: IPDCore

    def __init__(
        self,
        max_steps: int = 5,
        batch_size: Sequence[int] | torch.Size | int = (),
        device: torch.device | str = "cpu",
        *,
        validate_inputs: bool = True,
        incentives: bool = True,
    ) -> None:
        super().__init__(
            IPDCore(max_steps),
            batch_size=batch_size,
            device=device,
            validate_inputs=validate_inputs,
            incentives=incentives,
        )

    @property
    def optimum(self) -> float:
        """Best collective per-step reward (mutual cooperation, -2)."""
        return rules.ipd_optimum_per_step()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(max_steps={self.max_steps}, batch_size={tuple(self.batch_size)})"
