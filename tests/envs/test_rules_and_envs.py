"""Unit tests of the pure game rules (:mod:`pimbot_rl.envs.rules`) and of the batched TorchRL
envs :class:`EscapeRoomEnv` and :class:`IteratedPrisonersDilemmaEnv` (docs/SCIENCE.md §1-2).

Every test checks numbers written out by hand from docs/SCIENCE.md, not just that the code runs.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv, IteratedPrisonersDilemmaEnv, rules

L, S, D = rules.LEVER, rules.START, rules.DOOR
C, X = rules.COOPERATE, rules.DEFECT  # X = defect


# ---------------------------------------------------------------------------- helpers
def _step(env, action, incentive=None):
    """One ``env.step`` on the current state; returns the ``"next"`` tensordict."""
    batch = env.batch_size
    agents = {"action": torch.as_tensor(action, dtype=torch.int64)}
    if incentive is not None:
        agents["incentive"] = torch.as_tensor(incentive, dtype=torch.float32)
    td = TensorDict({keys.AGENTS: TensorDict(agents, batch_size=(*batch, env.n_agents))}, batch_size=batch)
    return env.step(td).get("next")


def _reference_observation(position: torch.Tensor, total_given: torch.Tensor) -> torch.Tensor:
    """docs/SCIENCE.md §1.2 observation written as explicit loops (the definition, not a fast path)."""
    n = position.shape[-1]
    flat_pos = position.reshape(-1, n)
    flat_tg = total_given.reshape(-1, n, n)
    out = torch.zeros(flat_pos.shape[0], n, 4 * n - 1, dtype=total_given.dtype)
    for b in range(flat_pos.shape[0]):
        for i in range(n):
            row = [0.0] * 3
            row[int(flat_pos[b, i])] = 1.0
            for j in range(n):
                if j != i:
                    oh = [0.0] * 3
                    oh[int(flat_pos[b, j])] = 1.0
                    row += oh
            row += [float(flat_tg[b, i, j]) for j in range(n) if j != i]
            out[b, i] = torch.tensor(row, dtype=total_given.dtype)
    return out.reshape(*position.shape[:-1], n, 4 * n - 1)


# ------------------------------------------------------------------ Escape Room rules
# (N, M, positions before, joint action, rewards, door_open, terminated)
ER_STEP_TABLE = [
    # ER(2,1)
    (2, 1, [S, S], [L, D], [-1, 10], True, True),
    (2, 1, [S, S], [S, S], [0, 0], False, False),
    (2, 1, [L, S], [L, D], [0, 10], True, True),  # staying at the lever costs nothing
    # the door is counted on *this* step's actions: agent 0 was at the lever but leaves it
    (2, 1, [L, D], [S, D], [-1, 0], False, False),
    (2, 1, [S, S], [L, L], [-1, -1], True, False),  # door open, nobody goes through
    (2, 1, [S, S], [D, D], [-1, -1], False, False),  # door closed: moving to it costs -1
    # ER(3,2)
    (3, 2, [S, S, S], [L, L, D], [-1, -1, 10], True, True),
    (3, 2, [S, S, S], [L, D, D], [-1, -1, -1], False, False),
    (3, 2, [L, L, D], [L, L, D], [0, 0, 10], True, True),
    # ER(4,2)
    (4, 2, [S, S, S, S], [L, L, D, D], [-1, -1, 10, 10], True, True),
    (4, 2, [S, S, S, S], [L, L, L, D], [-1, -1, -1, 10], True, True),
    (4, 2, [L, S, D, S], [L, S, D, D], [0, 0, 0, -1], False, False),
    # ER(4,3)
    (4, 3, [S, S, S, S], [L, L, L, D], [-1, -1, -1, 10], True, True),
    (4, 3, [S, S, S, S], [L, L, D, D], [-1, -1, -1, -1], False, False),
    # +10 through an open door takes priority over "stayed": already at the door, stays
    (4, 3, [D, D, D, D], [L, L, L, D], [-1, -1, -1, 10], True, True),
]


@pytest.mark.parametrize(
    ("n", "m", "pos", "act", "reward", "door", "terminated"),
    ER_STEP_TABLE,
    ids=[f"ER{r[0]}{r[1]}-{r[2]}-{r[3]}" for r in ER_STEP_TABLE],
)
def test_escape_room_step_rule(n, m, pos, act, reward, door, terminated):
    out = rules.escape_room_step(torch.tensor(pos), torch.tensor(act), m)
    assert out.reward.tolist() == [float(r) for r in reward]
    assert out.reward.dtype == torch.float32
    assert out.position.tolist() == act  # the moves are immediate
    assert bool(out.door_open) is door
    assert bool(out.terminated) is terminated


def test_escape_room_step_rule_broadcasts_over_batch():
    """The whole table at once, as a [K, 4] batch (rooms of the same N and M)."""
    rows = [r for r in ER_STEP_TABLE if r[0] == 4 and r[1] == 2]
    out = rules.escape_room_step(torch.tensor([r[2] for r in rows]), torch.tensor([r[3] for r in rows]), 2)
    assert out.reward.tolist() == [[float(x) for x in r[4]] for r in rows]
    assert out.door_open.tolist() == [r[5] for r in rows]
    assert out.terminated.tolist() == [r[6] for r in rows]


@pytest.mark.parametrize(("n", "m", "optimum"), [(2, 1, 9.0), (3, 2, 8.0), (4, 2, 18.0), (4, 3, 7.0)])
def test_escape_room_optimum(n, m, optimum):
    assert rules.escape_room_optimum(n, m) == optimum
    env = EscapeRoomEnv(n, m)
    assert env.optimum == optimum
    # ... and it is reached by M agents at the lever and N - M at the door on step 1
    nxt = _step(env, [L] * m + [D] * (n - m))
    assert nxt.get(keys.REWARD).sum().item() == optimum
    assert nxt.get(keys.TERMINATED).item() is True


@pytest.mark.parametrize(
    ("n", "m", "n_idle", "value"),
    [(4, 2, 1, 8.0), (2, 1, 1, 0.0), (4, 3, 1, 0.0), (3, 2, 1, 0.0), (4, 1, 1, 19.0),
     (4, 2, 2, 0.0), (4, 1, 2, 9.0)],
)  # fmt: skip
def test_escape_room_optimum_without(n, m, n_idle, value):
    assert rules.escape_room_optimum_without(n, m, n_idle) == value


@pytest.mark.parametrize(
    ("n", "m", "redundant"),
    [(4, 2, True), (2, 1, False), (4, 3, False), (3, 2, False), (3, 1, True), (5, 2, True)],
)
def test_is_redundant(n, m, redundant):
    assert rules.is_redundant(n, m) is redundant
    # redundancy is exactly "the room can still be solved without one (idle) agent"
    assert (rules.escape_room_optimum_without(n, m) > 0) is redundant


def test_others_index_and_incentive_sums():
    assert rules.others_index(4).tolist() == [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    inc = torch.tensor([[5.0, 1.0, 2.0], [3.0, 7.0, 0.5], [0.0, 4.0, 9.0]])
    assert rules.off_diagonal(inc).diagonal().tolist() == [0.0, 0.0, 0.0]
    assert rules.incentive_received(inc).flatten().tolist() == [3.0, 5.0, 2.5]  # columns
    assert rules.incentive_given(inc).flatten().tolist() == [3.0, 3.5, 4.0]  # rows
    assert rules.escape_room_obs_dim(2) == 7 and rules.escape_room_obs_dim(4) == 15


@pytest.mark.parametrize("batch", [(), (1,), (5,), (2, 3)])
@pytest.mark.parametrize("n", [2, 3, 4, 6])
def test_escape_room_observation_matches_spec_definition(batch, n):
    g = torch.Generator().manual_seed(n)
    position = torch.randint(0, 3, (*batch, n), generator=g)
    total_given = torch.randn(*batch, n, n, generator=g)
    obs = rules.escape_room_observation(position, total_given)
    assert obs.shape == (*batch, n, 4 * n - 1) and obs.dtype == torch.float32
    assert torch.equal(obs, _reference_observation(position, total_given))
    # a non-contiguous total_given and a float64 one take the same path
    tg_t = total_given.transpose(-1, -2)
    assert torch.equal(rules.escape_room_observation(position, tg_t), _reference_observation(position, tg_t))
    assert rules.escape_room_observation(position, total_given.double()).dtype == torch.float64


def test_escape_room_observation_hand_example():
    # ER(3, .): positions (lever, door, start)
    obs = rules.escape_room_observation(
        torch.tensor([L, D, S]),
        torch.tensor([[9.0, 1.0, 2.0], [3.0, 9.0, 0.5], [0.0, 4.0, 9.0]]),
    )
    assert obs.tolist() == [
        [1, 0, 0, 0, 0, 1, 0, 1, 0, 1.0, 2.0],
        [0, 0, 1, 1, 0, 0, 0, 1, 0, 3.0, 0.5],
        [0, 1, 0, 1, 0, 0, 0, 0, 1, 0.0, 4.0],
    ]


def test_escape_room_success():
    assert rules.escape_room_success(torch.tensor([True, False])).tolist() == [True, False]


# ---------------------------------------------------------------- Escape Room episodes
# (N, M, max_steps, joint actions, rewards per step, step at which it ends, how)
ER_EPISODES = [
    (2, 1, 5, [[L, D]], [[-1, 10]], 1, "terminated"),
    (2, 1, 5, [[L, S], [L, D]], [[-1, 0], [0, 10]], 2, "terminated"),
    # both walk to the (closed) door, then agent 0 opens it while agent 1 waits there
    (2, 1, 5, [[D, D], [L, D]], [[-1, -1], [-1, 10]], 2, "terminated"),
    (2, 1, 5, [[L, L], [L, D]], [[-1, -1], [0, 10]], 2, "terminated"),
    (3, 2, 5, [[L, L, D]], [[-1, -1, 10]], 1, "terminated"),
    (4, 2, 5, [[S] * 4] * 5, [[0] * 4] * 5, 5, "truncated"),
    (4, 2, 5, [[L, L, D, D]], [[-1, -1, 10, 10]], 1, "terminated"),
    (4, 3, 3, [[D, D, D, D], [L, D, D, D], [D, D, D, D]], [[-1] * 4, [-1, 0, 0, 0], [-1, 0, 0, 0]],
     3, "truncated"),
    (4, 3, 5, [[L, L, L, D]], [[-1, -1, -1, 10]], 1, "terminated"),
    # terminated on the very last step: terminated wins, truncated stays False (exclusive)
    (2, 1, 2, [[S, S], [L, D]], [[0, 0], [-1, 10]], 2, "terminated"),
    (2, 1, 1, [[L, D]], [[-1, 10]], 1, "terminated"),
    (2, 1, 1, [[L, S]], [[-1, 0]], 1, "truncated"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("n", "m", "max_steps", "actions", "rewards", "end", "how"),
    ER_EPISODES,
    ids=[f"ER{e[0]}{e[1]}-T{e[2]}-{e[3]}" for e in ER_EPISODES],
)
def test_escape_room_episode(n, m, max_steps, actions, rewards, end, how):
    env = EscapeRoomEnv(n, m, max_steps=max_steps)
    td = env.reset()
    assert td.get(keys.POSITION).tolist() == [S] * n
    assert not td.get(keys.DONE).item()
    for t, (action, reward) in enumerate(zip(actions, rewards), start=1):
        nxt = _step(env, action)
        assert nxt.get(keys.REWARD).shape == (n, 1)
        assert nxt.get(keys.REWARD).flatten().tolist() == [float(r) for r in reward]
        assert nxt.get(keys.POSITION).tolist() == action
        assert nxt.get(keys.STEP_COUNT).item() == t
        terminated, truncated = nxt.get(keys.TERMINATED).item(), nxt.get(keys.TRUNCATED).item()
        done = nxt.get(keys.DONE).item()
        if t < end:
            assert (terminated, truncated, done) == (False, False, False)
        else:
            assert (terminated, truncated, done) == (how == "terminated", how == "truncated", True)
        door = (torch.tensor(action) == L).sum().item() >= m
        assert nxt.get(keys.DOOR_OPEN).item() is door
    assert t == end


def test_escape_room_observation_and_incentive_totals_over_steps():
    """ER(3,2): the running "total given" in the observation, diagonal ignored, by hand."""
    env = EscapeRoomEnv(3, 2)
    td = env.reset()
    assert td.get(keys.OBSERVATION).tolist() == [[0, 1, 0, 0, 1, 0, 0, 1, 0, 0, 0]] * 3
    assert td.get(keys.INCENTIVE_RECEIVED).flatten().tolist() == [0.0] * 3
    i1 = [[5.0, 1.0, 2.0], [3.0, 7.0, 0.5], [0.0, 4.0, 9.0]]  # diagonal 5, 7, 9 ignored
    nxt = _step(env, [L, D, S], i1)  # one at the lever < M = 2: the door stays closed
    assert nxt.get(keys.REWARD).flatten().tolist() == [-1.0, -1.0, 0.0]
    assert nxt.get(keys.OBSERVATION).tolist() == [
        [1, 0, 0, 0, 0, 1, 0, 1, 0, 1.0, 2.0],
        [0, 0, 1, 1, 0, 0, 0, 1, 0, 3.0, 0.5],
        [0, 1, 0, 1, 0, 0, 0, 0, 1, 0.0, 4.0],
    ]
    assert nxt.get(keys.INCENTIVE_RECEIVED).flatten().tolist() == [3.0, 5.0, 2.5]
    assert nxt.get(keys.INCENTIVE_GIVEN).flatten().tolist() == [3.0, 3.5, 4.0]
    assert nxt.get(keys.TOTAL_GIVEN).tolist() == [[0, 1, 2], [3, 0, 0.5], [0, 4, 0]]

    i2 = [[-1.0, 0.25, 0.0], [1.0, 100.0, 1.0], [2.0, 0.0, -3.0]]
    nxt = _step(env, [S, S, S], i2)
    assert nxt.get(keys.REWARD).flatten().tolist() == [-1.0, -1.0, 0.0]
    assert nxt.get(keys.OBSERVATION).tolist() == [
        [0, 1, 0, 0, 1, 0, 0, 1, 0, 1.25, 2.0],
        [0, 1, 0, 0, 1, 0, 0, 1, 0, 4.0, 1.5],
        [0, 1, 0, 0, 1, 0, 0, 1, 0, 2.0, 4.0],
    ]
    assert nxt.get(keys.INCENTIVE_RECEIVED).flatten().tolist() == [3.0, 0.25, 1.0]
    assert nxt.get(keys.INCENTIVE_GIVEN).flatten().tolist() == [0.25, 2.0, 2.0]

    nxt = _step(env, [S, S, S])  # no incentive written: as if zeros, totals unchanged
    assert nxt.get(keys.OBSERVATION)[:, -2:].tolist() == [[1.25, 2.0], [4.0, 1.5], [2.0, 4.0]]
    assert nxt.get(keys.INCENTIVE_RECEIVED).flatten().tolist() == [0.0] * 3
    assert nxt.get(keys.INCENTIVE_GIVEN).flatten().tolist() == [0.0] * 3
    assert env.reset().get(keys.TOTAL_GIVEN).abs().sum().item() == 0.0


def test_escape_room_obs_is_what_observation_function_gives():
    env = EscapeRoomEnv(4, 2, batch_size=(6,))
    env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        nxt = _step(env, torch.randint(0, 3, (6, 4), generator=g), torch.rand(6, 4, 4, generator=g))
        expected = _reference_observation(nxt.get(keys.POSITION), nxt.get(keys.TOTAL_GIVEN))
        assert torch.equal(nxt.get(keys.OBSERVATION), expected)


# --------------------------------------------------------------------------------- IPD
IPD_TABLE = [
    (C, C, -1.0, -1.0, 0),
    (C, X, -3.0, 0.0, 1),
    (X, C, 0.0, -3.0, 2),
    (X, X, -2.0, -2.0, 3),
]


@pytest.mark.parametrize(("a0", "a1", "r0", "r1", "state"), IPD_TABLE)
def test_ipd_rule_and_env(a0, a1, r0, r1, state):
    reward, new_state = rules.ipd_step(torch.tensor([a0, a1]))
    assert reward.tolist() == [r0, r1] and int(new_state) == state == 2 * a0 + a1
    env = IteratedPrisonersDilemmaEnv()
    td = env.reset()
    assert td.get(keys.OBSERVATION).tolist() == [[0, 0, 0, 0, 1]] * 2  # state 4 at reset
    assert td.get(keys.IPD_STATE).tolist() == [4]
    nxt = _step(env, [a0, a1])
    assert nxt.get(keys.REWARD).flatten().tolist() == [r0, r1]
    onehot = [0.0] * 5
    onehot[state] = 1.0
    assert nxt.get(keys.OBSERVATION).tolist() == [onehot, onehot]  # same for both agents
    assert nxt.get(keys.IPD_STATE).tolist() == [state]


def test_ipd_all_joint_actions_batched():
    reward, state = rules.ipd_step(torch.tensor([[a0, a1] for a0, a1, *_ in IPD_TABLE]))
    assert reward.tolist() == [[r0, r1] for _, _, r0, r1, _ in IPD_TABLE]
    assert state.tolist() == [0, 1, 2, 3]
    assert rules.ipd_optimum_per_step() == -2.0
    assert IteratedPrisonersDilemmaEnv().optimum == -2.0


@pytest.mark.parametrize("max_steps", [1, 3, 5])
def test_ipd_never_terminates_and_truncates_at_max_steps(max_steps):
    env = IteratedPrisonersDilemmaEnv(max_steps=max_steps, batch_size=(4,))
    env.reset()
    actions = torch.tensor([[C, C], [C, X], [X, C], [X, X]])
    expected = torch.tensor([[-1.0, -1.0], [-3.0, 0.0], [0.0, -3.0], [-2.0, -2.0]])
    for t in range(1, max_steps + 1):
        nxt = _step(env, actions)
        assert not nxt.get(keys.TERMINATED).any()
        assert nxt.get(keys.TRUNCATED).flatten().tolist() == [t == max_steps] * 4
        assert nxt.get(keys.DONE).flatten().tolist() == [t == max_steps] * 4
        assert nxt.get(keys.STEP_COUNT).flatten().tolist() == [t] * 4
        assert torch.equal(nxt.get(keys.REWARD).squeeze(-1), expected)
        assert nxt.get(keys.IPD_STATE).flatten().tolist() == (2 * actions[:, 0] + actions[:, 1]).tolist()
        actions, expected = actions.roll(1, 0), expected.roll(1, 0)


# ---------------------------------------------------------------------------- batching
def _scripted_policy(actions: torch.Tensor, incentives: torch.Tensor | None):
    """A policy that replays ``actions[t]`` (and ``incentives[t]``) at rollout step t."""
    t = [0]

    def policy(td):
        td.set(keys.ACTION, actions[t[0]].clone())
        if incentives is not None:
            td.set(keys.INCENTIVE, incentives[t[0]].clone())
        t[0] += 1
        return td

    return policy


@pytest.mark.parametrize("batch", [(5,), (2, 3)])
@pytest.mark.parametrize(
    "make", [lambda b: EscapeRoomEnv(4, 2, batch_size=b), lambda b: EscapeRoomEnv(2, 1,
             max_steps=3, batch_size=b), lambda b: IteratedPrisonersDilemmaEnv(batch_size=b)],
    ids=["ER42", "ER21-T3", "IPD"],
)  # fmt: skip
def test_batch_equals_envs_stepped_one_by_one(batch, make):
    steps = 12  # several episodes each, with auto-resets at different times
    env = make(batch)
    n, n_actions = env.n_agents, env.core.n_actions
    g = torch.Generator().manual_seed(1)
    actions = torch.randint(0, n_actions, (steps, *batch, n), generator=g)
    incentives = torch.rand(steps, *batch, n, n, generator=g) * 2
    batched = env.rollout(steps, _scripted_policy(actions, incentives), break_when_any_done=False)
    assert batched.batch_size == (*batch, steps)
    assert batched.get(("next", keys.DONE)).any()
    for idx in torch.cartesian_prod(*[torch.arange(b) for b in batch]).reshape(-1, len(batch)):
        idx = tuple(idx.tolist())
        single_env = make(())
        single = single_env.rollout(
            steps,
            _scripted_policy(actions[(slice(None), *idx)], incentives[(slice(None), *idx)]),
            break_when_any_done=False,
        )
        expected = batched[idx]
        for key in single.keys(True, True):
            assert torch.equal(single.get(key), expected.get(key)), (idx, key)


@pytest.mark.parametrize("make", [lambda: EscapeRoomEnv(3, 2, batch_size=(4,)),
                                  lambda: IteratedPrisonersDilemmaEnv(batch_size=(4,))],
                         ids=["ER32", "IPD"])  # fmt: skip
def test_rollout_without_incentive_equals_zero_incentive(make):
    steps, env_a, env_b = 8, make(), make()
    n = env_a.n_agents
    actions = torch.randint(0, env_a.core.n_actions, (steps, 4, n), generator=torch.Generator())
    a = env_a.rollout(steps, _scripted_policy(actions, None), break_when_any_done=False)
    b = env_b.rollout(
        steps, _scripted_policy(actions, torch.zeros(steps, 4, n, n)), break_when_any_done=False
    )
    assert keys.INCENTIVE not in a.keys(True)
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key
    assert a.get(("next", *keys.INCENTIVE_RECEIVED)).abs().sum() == 0


def test_rollout_records_executed_moves_and_running_totals():
    """Invariants over an auto-resetting rollout: next position == action (moves are
    immediate), the step after a done starts from the start, and "total given" restarts
    with every episode (guards against outputs aliasing state that a reset rewrites).
    """
    steps, batch = 12, 64
    env = EscapeRoomEnv(2, 1, batch_size=(batch,))
    g = torch.Generator().manual_seed(0)
    actions = torch.randint(0, 3, (steps, batch, 2), generator=g)
    td = env.rollout(
        steps, _scripted_policy(actions, torch.ones(steps, batch, 2, 2)), break_when_any_done=False
    )
    assert torch.equal(td.get(("next", *keys.POSITION)), actions.transpose(0, 1))
    done = td.get(("next", keys.DONE)).squeeze(-1)
    assert done.any() and (~done).any()
    after_done = td.get(keys.POSITION)[:, 1:][done[:, :-1]]
    assert (after_done == S).all()
    # one unit given to the other agent per step: the total equals the step count
    total = td.get(("next", *keys.TOTAL_GIVEN))
    count = td.get(("next", keys.STEP_COUNT)).squeeze(-1).float()
    assert torch.equal(total[..., 0, 1], count) and torch.equal(total[..., 1, 0], count)
    assert total.diagonal(dim1=-2, dim2=-1).abs().sum() == 0


# ------------------------------------------------------------------------ partial reset
@pytest.mark.parametrize("batch", [(4,), (2, 2)])
def test_partial_reset_only_touches_masked_envs(batch):
    """Only the envs flagged in ``"_reset"`` restart; the others keep position and totals.

    TorchRL's contract: the input tensordict carries the current data (as in a rollout,
    after ``step_mdp``); the output has the fresh data where ``_reset`` is set and keeps
    the input's elsewhere. The env's own state must agree with that output.
    """
    env = EscapeRoomEnv(3, 2, batch_size=batch)
    td = env.reset()
    action = torch.tensor([L, D, S]).expand(*batch, 3).clone()  # one at the lever: no door
    inc = torch.arange(1.0, 10.0).view(3, 3).expand(*batch, 3, 3).clone()
    for _ in range(2):
        td.set(keys.ACTION, action)
        td.set(keys.INCENTIVE, inc)
        td = step_mdp(env.step(td))
    assert not td.get(keys.DONE).any()
    mask = torch.tensor([True, False, True, False]).view(*batch, 1)
    td.set(keys.RESET, mask)
    out = env.reset(td)
    flat_mask = mask.flatten().tolist()
    state = env.state
    views = {
        "output": (out.get(keys.POSITION), out.get(keys.TOTAL_GIVEN), out.get(keys.STEP_COUNT)),
        "env state": (state["position"], state["total_given"], state["t"]),
    }
    for name, (position, total, step) in views.items():
        position, total = position.reshape(4, 3).tolist(), total.reshape(4, 3, 3).tolist()
        step = step.flatten().tolist()
        for k, was_reset in enumerate(flat_mask):
            if was_reset:
                assert (position[k], total[k], step[k]) == ([S] * 3, [[0] * 3] * 3, 0), name
            else:
                # two steps of the incentive 1..9, diagonal ignored
                assert position[k] == [L, D, S], name
                assert total[k] == [[0, 4, 6], [8, 0, 12], [14, 16, 0]], name
                assert step[k] == 2, name
    obs = out.get(keys.OBSERVATION).reshape(4, 3, 11)
    for k, was_reset in enumerate(flat_mask):
        if was_reset:
            assert obs[k].tolist() == [[0, 1, 0, 0, 1, 0, 0, 1, 0, 0, 0]] * 3
        else:
            assert obs[k, 0].tolist() == [1, 0, 0, 0, 0, 1, 0, 1, 0, 4, 6]
    # the kept envs go on counting towards truncation from where they were
    nxt = _step(env, action, inc)
    assert nxt.get(keys.STEP_COUNT).flatten().tolist() == [1 if m else 3 for m in flat_mask]
    assert nxt.get(keys.TOTAL_GIVEN).reshape(4, 3, 3)[:, 0, 1].tolist() == [
        2.0 if m else 6.0 for m in flat_mask
    ]


# ----------------------------------------------------------------------------- seeding
def test_seeding_randomize_is_deterministic():
    def starts(seed, n_resets=2):
        env = EscapeRoomEnv(4, 2, randomize=True, batch_size=(64,))
        env.set_seed(seed)
        return [env.reset().get(keys.POSITION).clone() for _ in range(n_resets)]

    a, b, c = starts(3), starts(3), starts(4)
    assert all(torch.equal(x, y) for x, y in zip(a, b))  # same seed: same starts
    assert not torch.equal(a[0], c[0])  # different seeds differ
    assert not torch.equal(a[0], a[1])  # the stream goes on from one reset to the next
    # all three positions occur: the starts are really random
    assert set(a[0].unique().tolist()) == {L, S, D}
    # the observation agrees with the drawn positions
    env = EscapeRoomEnv(4, 2, randomize=True, batch_size=(64,))
    env.set_seed(3)
    td = env.reset()
    assert torch.equal(td.get(keys.POSITION), a[0])
    assert torch.equal(td.get(keys.OBSERVATION), _reference_observation(a[0], torch.zeros(64, 4, 4)))


def test_without_randomize_everyone_starts_at_the_start():
    env = EscapeRoomEnv(4, 2, batch_size=(16,))
    env.set_seed(123)
    assert (env.reset().get(keys.POSITION) == S).all()


# ------------------------------------------------------------------------ spec checks
@pytest.mark.parametrize("batch", [(), (1,), (7,), (64, 3)])
@pytest.mark.parametrize(
    "make",
    [
        lambda b: EscapeRoomEnv(4, 2, batch_size=b),
        lambda b: EscapeRoomEnv(2, 1, randomize=True, batch_size=b),
        lambda b: IteratedPrisonersDilemmaEnv(batch_size=b),
    ],
    ids=["ER42", "ER21-random", "IPD"],
)
def test_check_env_specs(batch, make):
    env = make(batch)
    check_env_specs(env, seed=0)
    assert env.batch_size == batch
    assert env.reset().get(keys.OBSERVATION).shape[: len(batch)] == batch


# ------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_agents": 1, "min_at_lever": 1}, "n_agents"),
        ({"n_agents": 0, "min_at_lever": 1}, "n_agents"),
        ({"n_agents": 2.0, "min_at_lever": 1}, "n_agents"),
        ({"n_agents": True, "min_at_lever": 1}, "n_agents"),
        ({"n_agents": 3, "min_at_lever": 0}, "min_at_lever"),
        ({"n_agents": 3, "min_at_lever": 3}, "min_at_lever"),
        ({"n_agents": 3, "min_at_lever": 4}, "min_at_lever"),
        ({"n_agents": 3, "min_at_lever": 1.5}, "min_at_lever"),
        ({"n_agents": 2, "min_at_lever": 1, "max_steps": 0}, "max_steps"),
        ({"n_agents": 2, "min_at_lever": 1, "max_steps": 2.5}, "max_steps"),
        ({"n_agents": 2, "min_at_lever": 1, "batch_size": (0,)}, "batch_size"),
    ],
)
def test_escape_room_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EscapeRoomEnv(**kwargs)


@pytest.mark.parametrize("fn", [rules.escape_room_optimum, rules.is_redundant,
                                rules.escape_room_optimum_without])  # fmt: skip
def test_rule_helpers_validate(fn):
    with pytest.raises(ValueError, match="min_at_lever"):
        fn(4, 4)
    with pytest.raises(ValueError, match="n_agents"):
        fn(1, 1)


def test_ipd_bad_arguments():
    with pytest.raises(ValueError, match="max_steps"):
        IteratedPrisonersDilemmaEnv(max_steps=0)
    with pytest.raises(ValueError, match="batch_size"):
        IteratedPrisonersDilemmaEnv(batch_size=(3, 0))


@pytest.mark.parametrize(
    ("action", "incentive", "match"),
    [
        ([[0, 3]] * 2, None, r"action.*\{0, \.\.\., 2\}.*\[3\]"),
        ([[-1, 0]] * 2, None, r"action.*\[-1\]"),
        (torch.tensor([[0.0, 2.0]] * 2), None, "integer"),
        (torch.tensor([[True, False]] * 2), None, "integer"),
        ([0, 2], None, r"action.*shape"),
        ([[0, 2, 1]] * 2, None, r"action.*shape"),
        ([[0, 2]] * 2, torch.zeros(2, 2), r"incentive.*shape"),
        ([[0, 2]] * 2, torch.zeros(2, 3, 3), r"incentive.*shape"),
        ([[0, 2]] * 2, torch.full((2, 2, 2), float("nan")), "NaN"),
    ],
    ids=["too-large", "negative", "float", "bool", "no-batch-dim", "too-many-agents",
         "incentive-2d", "incentive-wrong-n", "incentive-nan"],
)  # fmt: skip
def test_escape_room_bad_step_inputs(action, incentive, match):
    env = EscapeRoomEnv(2, 1, batch_size=(2,))
    env.reset()
    agents = {"action": torch.as_tensor(action)}
    if incentive is not None:
        agents["incentive"] = incentive
    # A tensordict without batch dims, handed to the env's own step: EnvBase.step would
    # reject a wrong batch shape before the env's validation could name the bad key.
    td = TensorDict({keys.AGENTS: TensorDict(agents, batch_size=())}, batch_size=())
    with pytest.raises(ValueError, match=match):
        env._step(td)


def test_bad_action_through_public_step():
    env = EscapeRoomEnv(2, 1)
    env.reset()
    with pytest.raises(ValueError, match=r"action.*\[5\]"):
        _step(env, [0, 5])
    with pytest.raises(ValueError, match="integer"):
        env.step(
            TensorDict(
                {keys.AGENTS: TensorDict({"action": torch.tensor([0.0, 2.0])}, batch_size=(2,))},
                batch_size=(),
            )
        )
    env = EscapeRoomEnv(3, 2, batch_size=(2,))
    env.reset()
    with pytest.raises(ValueError, match=r"incentive.*shape"):
        _step(env, [[0, 0, 2]] * 2, torch.zeros(2, 3, 2))
    ipd = IteratedPrisonersDilemmaEnv()
    ipd.reset()
    with pytest.raises(ValueError, match=r"\{0, \.\.\., 1\}"):
        _step(ipd, [0, 2])


@pytest.mark.parametrize(
    "make", [lambda: EscapeRoomEnv(2, 1, max_steps=2), lambda: IteratedPrisonersDilemmaEnv(2)]
)
def test_unbatched_rollout_auto_resets(make):
    """Regression: a batch_size () env raised TypeError at its first auto-reset in
    ``rollout(break_when_any_done=False)`` (``_mask_like`` called ``view()`` with no size).
    """
    env = make()

    def stay(td):  # action 1: ER stays at the start, IPD defects; never terminates early
        td.set(keys.ACTION, torch.ones(env.n_agents, dtype=torch.int64))
        return td

    td = env.rollout(7, stay, break_when_any_done=False)  # truncated every 2 steps
    assert td.get(("next", keys.STEP_COUNT)).flatten().tolist() == [1, 2, 1, 2, 1, 2, 1]
    assert td.get(("next", keys.DONE)).flatten().tolist() == [False, True] * 3 + [False]


@pytest.mark.parametrize("extra", [(), (3,)], ids=["rooms", "rooms_x_episodes"])
def test_rooms_of_one_batch_with_their_own_m_step_as_each_room_alone(extra):
    """ER(4, M_r) rooms side by side (a pack of ER(4,2) and ER(4,3) jobs) are each ER(4, M_r)."""
    from pimbot_rl.envs.escape_room import EscapeRoomCore

    ms = [1, 2, 3, 2, 3, 3]
    g = torch.Generator().manual_seed(0)
    mixed = EscapeRoomCore(4, 2)
    mixed.set_room_min_at_lever(ms)
    shape = torch.Size([len(ms), *extra])
    state = mixed.initial_state(shape, torch.device("cpu"), None)
    alone = {m: EscapeRoomCore(4, m) for m in set(ms)}
    alone_states = [alone[m].initial_state(torch.Size(extra), torch.device("cpu"), None) for m in ms]
    opened = set()
    for _ in range(8):
        action = torch.randint(0, 3, (*shape, 4), generator=g)
        incentive = torch.rand((*shape, 4, 4), generator=g)
        state, out = mixed.step(state, action, incentive)
        for r, m in enumerate(ms):
            alone_states[r], ref = alone[m].step(alone_states[r], action[r], incentive[r])
            assert torch.equal(out.reward[r], ref.reward) and torch.equal(out.terminated[r], ref.terminated)
            assert torch.equal(out.extras[keys.DOOR_OPEN][r], ref.extras[keys.DOOR_OPEN])
            opened |= {(m, bool(o)) for o in ref.extras[keys.DOOR_OPEN].flatten()}
    assert {(3, True), (3, False), (1, True)} <= opened  # the rooms' own thresholds were exercised
    # back to one M for every room
    mixed.set_room_min_at_lever(None)
    assert mixed.optimum == rules.escape_room_optimum(4, 2)


def test_per_room_m_is_checked_and_has_no_single_optimum():
    from pimbot_rl.envs.escape_room import EscapeRoomCore

    core = EscapeRoomCore(4, 2)
    for bad, match in (
        ([2, 4], "min_at_lever must be < n_agents"),
        ([0], ">= 1"),
        ([], "non-empty"),
        ("23", "non-empty"),
        ([2.5], "must be an int"),
    ):
        with pytest.raises(ValueError, match=match):
            core.set_room_min_at_lever(bad)
    core.set_room_min_at_lever([2, 3])
    with pytest.raises(ValueError, match="different M"):
        _ = core.optimum
    state = core.initial_state(torch.Size([3]), torch.device("cpu"), None)
    with pytest.raises(ValueError, match="an M for each of 2 rooms"):
        core.step(state, torch.zeros(3, 4, dtype=torch.long), torch.zeros(3, 4, 4))
    core.set_room_min_at_lever([3, 3])
    assert core.optimum == rules.escape_room_optimum(4, 3)
