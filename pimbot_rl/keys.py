"""Tensordict keys shared by every part of pimbot_rl.

This is a leaf module: it imports nothing from the package. Environments, transforms,
objectives and trainers refer to data only through these names (or through keys passed in
by the user), never through string literals scattered in their bodies.

All per-agent entries live under the group ``"agents"`` and carry the agent dimension right
after the batch dimensions, e.g. ``("agents", "reward")`` has shape ``[*B, n_agents, 1]``.
"""

from __future__ import annotations

AGENTS = "agents"

#: ``[*B, N]`` int64 — the executed move of every agent.
ACTION = (AGENTS, "action")
#: ``[*B, N, N]`` float — row ``i`` is what agent ``i`` gives each agent ``j`` this step.
INCENTIVE = (AGENTS, "incentive")
#: ``[*B, N, obs_dim]`` float — per-agent observation.
OBSERVATION = (AGENTS, "observation")
#: ``[*B, N, 1]`` float — extrinsic (environment) reward only.
REWARD = (AGENTS, "reward")
#: ``[*B, N, 1]`` float — incentive received this step (column sums of the incentive matrix
#: without its diagonal).
INCENTIVE_RECEIVED = (AGENTS, "incentive_received")
#: ``[*B, N, 1]`` float — incentive given this step (row sums without the diagonal).
INCENTIVE_GIVEN = (AGENTS, "incentive_given")
#: ``[*B, N, N]`` float — running total of incentives given, row = giver (Escape Room).
TOTAL_GIVEN = (AGENTS, "total_given")
#: ``[*B, N]`` int64 — Escape Room position of every agent (0 lever, 1 start, 2 door).
POSITION = (AGENTS, "position")
#: ``[*B, N, |A|]`` float — action probabilities of the exploration-mixed policy.
PROBS = (AGENTS, "probs")
#: ``[*B, N]`` float — log-probability of the sampled action.
ACTION_LOG_PROB = (AGENTS, "action_log_prob")
#: ``[*B, N, 1]`` float — the reward an agent learns its policy from (extrinsic + received,
#: possibly rewritten by a learn-time manipulation or a defence).
LEARNING_REWARD = (AGENTS, "learning_reward")
#: ``[*B, N, 1]`` float — per-agent sign/scale of the policy objective (reverse policy).
OBJECTIVE_SCALE = (AGENTS, "objective_scale")
#: ``[*B, N, 1]`` float — the reward each *giver's* incentive objective credits on τ̂ (LIO's
#: outer step): its own extrinsic reward, unless a learn-time manipulation gives the giver
#: another objective (a learned incentive attack credits a mix of every agent's reward).
OUTER_REWARD = (AGENTS, "outer_reward")
#: ``[*P, N, 1]`` float — 1 for a giver whose incentive parameters only its own optimiser may move
#: (per seed row; a learned incentive attack under the coupled rule), else 0.
EXCLUSIVE_GIVER = (AGENTS, "exclusive_giver")
#: ``[*B, N]`` int64 — the action the policy chose before an act-time manipulation.
INTENDED_ACTION = (AGENTS, "intended_action")
#: ``[*B, N, 1]`` float — energy a simulated robot spent this step (joules).
ENERGY = (AGENTS, "energy")
#: ``[*B, N, 1]`` float — distance a simulated robot drove this step (metres).
DISTANCE = (AGENTS, "distance")
#: ``[*B, N, 1]`` bool — the robot's target zone was not reached this step (blocked).
BLOCKED = (AGENTS, "blocked")
#: ``[*B, N, 1]`` bool — the robot came within contact range of another robot or a wall this step.
COLLIDED = (AGENTS, "collided")

DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
RESET = "_reset"
#: ``[*B, 1]`` bool — Escape Room: the door was open on this step.
DOOR_OPEN = "door_open"
#: ``[*B, 1]`` int64 — steps taken in the current episode.
STEP_COUNT = "step_count"
#: ``[*B, 1]`` int64 — Iterated Prisoner's Dilemma: memory-1 state (4 at reset).
IPD_STATE = "ipd_state"

#: entry of the raw-tensor dicts handed to learn-time transforms: how many leading "copy" dims
#: (the LIO loss's per-giver lookahead copies) come before the data's own batch dims
LEAD_DIMS = "_lead_dims"

__all__ = [name for name in dir() if name.isupper()]
