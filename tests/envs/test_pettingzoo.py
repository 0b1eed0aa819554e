"""Tests of the PettingZoo ``ParallelEnv`` adapters (:mod:`pimbot_rl.envs.pettingzoo`).

The adapters must pass PettingZoo's own contract tests, agree step by step with the torch
env they wrap, and survive TorchRL's ``PettingZooWrapper`` round trip.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo.test import parallel_api_test, parallel_seed_test
from tensordict import TensorDict
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import MarlGroupMapType, check_env_specs

from pimbot_rl import keys
from pimbot_rl.envs import (
    EscapeRoomEnv,
    IteratedPrisonersDilemmaEnv,
    escape_room_parallel_env,
    ipd_parallel_env,
)

# TorchRL 0.15 warns that it was tested against PettingZoo 1.24.3; we pin 1.27 on purpose.
pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")

L, S, D = 0, 1, 2

FACTORIES = {
    "ER21": lambda inc: escape_room_parallel_env(2, 1, with_incentives=inc),
    "ER32": lambda inc: escape_room_parallel_env(3, 2, with_incentives=inc),
    "ER42-random": lambda inc: escape_room_parallel_env(4, 2, randomize=True, with_incentives=inc),
    "ER43-T3": lambda inc: escape_room_parallel_env(4, 3, max_steps=3, with_incentives=inc),
    "IPD": lambda inc: ipd_parallel_env(with_incentives=inc),
}
INCENTIVES = pytest.mark.parametrize("inc", [False, True], ids=["moves", "incentives"])
GAMES = pytest.mark.parametrize("name", list(FACTORIES))


def _torch_twin(name: str):
    """The torch env that the factory ``name`` wraps, built independently."""
    return {
        "ER21": lambda: EscapeRoomEnv(2, 1),
        "ER32": lambda: EscapeRoomEnv(3, 2),
        "ER42-random": lambda: EscapeRoomEnv(4, 2, randomize=True),
        "ER43-T3": lambda: EscapeRoomEnv(4, 3, max_steps=3),
        "IPD": lambda: IteratedPrisonersDilemmaEnv(),
    }[name]()


# ---------------------------------------------------------------- PettingZoo contract
@GAMES
@INCENTIVES
def test_parallel_api_test(name, inc):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(FACTORIES[name](inc), num_cycles=50)
    # the API test reports most contract problems as warnings, not failures
    assert not [w for w in caught if "pettingzoo" in w.filename], [str(w.message) for w in caught]


@GAMES
@INCENTIVES
def test_parallel_seed_test(name, inc):
    parallel_seed_test(lambda: FACTORIES[name](inc))


@GAMES
@INCENTIVES
def test_spaces(name, inc):
    env = FACTORIES[name](inc)
    n = len(env.possible_agents)
    assert env.possible_agents == [f"agent_{i}" for i in range(n)]
    obs, _ = env.reset(seed=0)
    dim = 5 if name == "IPD" else 4 * n - 1
    n_actions = 2 if name == "IPD" else 3
    for agent in env.possible_agents:
        space = env.observation_space(agent)
        assert isinstance(space, spaces.Box) and space.shape == (dim,)
        assert space.dtype == np.float32 and obs[agent].dtype == np.float32
        assert space.contains(obs[agent])
        action_space = env.action_space(agent)
        if inc:
            assert isinstance(action_space, spaces.Dict)
            assert action_space["move"] == spaces.Discrete(n_actions)
            assert action_space["incentive"].shape == (n,)
        else:
            assert action_space == spaces.Discrete(n_actions)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_reset_seed_is_deterministic(seed):
    a, b = (escape_room_parallel_env(4, 2, randomize=True) for _ in range(2))
    oa, _ = a.reset(seed=seed)
    ob, _ = b.reset(seed=seed)
    assert all(np.array_equal(oa[k], ob[k]) for k in oa)
    # and reseeding the same env replays the same start
    oa2, _ = a.reset(seed=seed)
    assert all(np.array_equal(oa[k], oa2[k]) for k in oa)


def test_different_seeds_give_different_starts():
    env = escape_room_parallel_env(4, 2, randomize=True)
    starts = {tuple(np.concatenate(list(env.reset(seed=s)[0].values()))) for s in range(10)}
    assert len(starts) > 1
    # without randomize every seed starts everyone at the start
    env = escape_room_parallel_env(4, 2)
    for seed in range(5):
        _, infos = env.reset(seed=seed)
        assert [infos[a]["position"] for a in env.agents] == [S] * 4


# ----------------------------------------------------------- agreement with torch env
@GAMES
@INCENTIVES
def test_observations_rewards_and_infos_equal_the_torch_env(name, inc):
    """Random episodes through the adapter and through an independent torch env agree."""
    env, twin = FACTORIES[name](inc), _torch_twin(name)
    n = len(env.possible_agents)
    for episode in range(3):
        obs, infos = env.reset(seed=10 + episode)
        twin.set_seed(10 + episode)
        td = twin.reset()
        for i, agent in enumerate(env.possible_agents):
            env.action_space(agent).seed(100 * episode + i)
        while env.agents:
            np.testing.assert_array_equal(
                np.stack([obs[a] for a in env.possible_agents]), td.get(keys.OBSERVATION).numpy()
            )
            actions = {a: env.action_space(a).sample() for a in env.agents}
            obs, rewards, terms, truncs, infos = env.step(actions)
            moves = [actions[a]["move"] if inc else actions[a] for a in env.possible_agents]
            agents_td = {"action": torch.tensor(moves)}
            if inc:
                agents_td["incentive"] = torch.from_numpy(
                    np.stack([actions[a]["incentive"] for a in env.possible_agents])
                )
            td.set(keys.AGENTS, TensorDict(agents_td, batch_size=(n,)))
            nxt = twin.step(td).get("next")
            reward = nxt.get(keys.REWARD).flatten().tolist()
            received = nxt.get(keys.INCENTIVE_RECEIVED).flatten().tolist()
            given = nxt.get(keys.INCENTIVE_GIVEN).flatten().tolist()
            for i, agent in enumerate(env.possible_agents):
                assert rewards[agent] == reward[i]
                assert terms[agent] is nxt.get(keys.TERMINATED).item()
                assert truncs[agent] is nxt.get(keys.TRUNCATED).item()
                assert infos[agent]["incentive_received"] == pytest.approx(received[i], rel=0)
                assert infos[agent]["incentive_given"] == pytest.approx(given[i], rel=0)
                if not inc:
                    assert received[i] == given[i] == 0.0
            td = nxt
        np.testing.assert_array_equal(
            np.stack([obs[a] for a in env.possible_agents]), td.get(keys.OBSERVATION).numpy()
        )


def test_incentives_feed_the_observed_totals():
    """ER(3,2): what agent i gives appears in its observation's running totals."""
    env = escape_room_parallel_env(3, 2, with_incentives=True)
    env.reset()
    rows = {"agent_0": [5.0, 1.0, 2.0], "agent_1": [3.0, 7.0, 0.5], "agent_2": [0.0, 4.0, 9.0]}
    moves = {"agent_0": L, "agent_1": D, "agent_2": S}  # door stays closed
    actions = {a: {"move": moves[a], "incentive": np.array(rows[a])} for a in rows}
    obs, rewards, terms, _, infos = env.step(actions)
    assert rewards == {"agent_0": -1.0, "agent_1": -1.0, "agent_2": 0.0}
    assert obs["agent_0"].tolist() == [1, 0, 0, 0, 0, 1, 0, 1, 0, 1.0, 2.0]
    assert obs["agent_1"].tolist() == [0, 0, 1, 1, 0, 0, 0, 1, 0, 3.0, 0.5]
    assert obs["agent_2"].tolist() == [0, 1, 0, 1, 0, 0, 0, 0, 1, 0.0, 4.0]
    assert [infos[a]["incentive_received"] for a in rows] == [3.0, 5.0, 2.5]
    assert [infos[a]["incentive_given"] for a in rows] == [3.0, 3.5, 4.0]
    assert [infos[a]["position"] for a in rows] == [L, D, S]
    assert not any(terms.values()) and not infos["agent_0"]["door_open"]
    obs, *_ = env.step(actions)
    assert obs["agent_1"][-2:].tolist() == [6.0, 1.0]


# -------------------------------------------------------------------- fixed episodes
def test_escape_room_lever_and_door_episode():
    env = escape_room_parallel_env(2, 1, render_mode="ansi")
    obs, infos = env.reset(seed=0)
    assert env.agents == ["agent_0", "agent_1"]
    assert obs["agent_0"].tolist() == [0, 1, 0, 0, 1, 0, 0]
    assert infos["agent_0"] == {
        "incentive_received": 0.0,
        "incentive_given": 0.0,
        "position": S,
        "door_open": False,
    }
    obs, rewards, terms, truncs, infos = env.step({"agent_0": L, "agent_1": D})
    assert rewards == {"agent_0": -1.0, "agent_1": 10.0}
    assert terms == {"agent_0": True, "agent_1": True}
    assert truncs == {"agent_0": False, "agent_1": False}
    assert obs["agent_0"].tolist() == [1, 0, 0, 0, 0, 1, 0]
    assert obs["agent_1"].tolist() == [0, 0, 1, 1, 0, 0, 0]
    assert infos["agent_1"]["door_open"] is True
    assert env.agents == []
    assert env.render() == "step 1: agent_0@lever, agent_1@door; door open"
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == ["agent_0", "agent_1"]


def test_escape_room_episode_matches_torch_env_for_fixed_actions():
    sequence = [[D, D, S, S], [S, D, D, D], [L, S, D, S], [L, L, D, D]]
    env, twin = escape_room_parallel_env(4, 2), EscapeRoomEnv(4, 2)
    env.reset()
    td = twin.reset()
    returns = dict.fromkeys(env.possible_agents, 0.0)
    for t, joint in enumerate(sequence, start=1):
        _, rewards, terms, truncs, _ = env.step(dict(zip(env.possible_agents, joint)))
        td.set(keys.AGENTS, TensorDict({"action": torch.tensor(joint)}, batch_size=(4,)))
        td = twin.step(td).get("next")
        assert list(rewards.values()) == td.get(keys.REWARD).flatten().tolist()
        for agent, r in rewards.items():
            returns[agent] += r
        assert all(terms.values()) is (t == len(sequence))
        assert not any(truncs.values())
    # by hand, per step: [-1,-1,0,0] [-1,0,-1,-1] [-1,-1,0,-1] (one at the lever: closed)
    # [0,-1,10,10] (two at the lever: open, and staying at the door earns +10 too)
    assert list(returns.values()) == [-3.0, -3.0, 9.0, 8.0]
    assert env.agents == []


def test_escape_room_truncation():
    env = escape_room_parallel_env(2, 1, max_steps=3)
    env.reset()
    for t in range(1, 4):
        _, rewards, terms, truncs, _ = env.step({"agent_0": S, "agent_1": S})
        assert rewards == {"agent_0": 0.0, "agent_1": 0.0}
        assert not any(terms.values())
        assert all(truncs.values()) is (t == 3)
    assert env.agents == []


def test_ipd_episode():
    env = ipd_parallel_env(max_steps=4, render_mode="ansi")
    obs, infos = env.reset()
    assert obs["agent_0"].tolist() == obs["agent_1"].tolist() == [0, 0, 0, 0, 1]
    assert infos["agent_0"]["ipd_state"] == 4
    table = [((0, 0), (-1.0, -1.0), 0), ((0, 1), (-3.0, 0.0), 1), ((1, 0), (0.0, -3.0), 2),
             ((1, 1), (-2.0, -2.0), 3)]  # fmt: skip
    for t, ((a0, a1), (r0, r1), state) in enumerate(table, start=1):
        obs, rewards, terms, truncs, infos = env.step({"agent_0": a0, "agent_1": a1})
        assert rewards == {"agent_0": r0, "agent_1": r1}
        onehot = [0.0] * 5
        onehot[state] = 1.0
        assert obs["agent_0"].tolist() == obs["agent_1"].tolist() == onehot
        assert infos["agent_1"]["ipd_state"] == state
        assert not any(terms.values())  # never terminated
        assert all(truncs.values()) is (t == 4)
    assert env.render() == "step 4: last round DD"
    assert env.agents == []


def test_human_render_prints(capsys):
    env = ipd_parallel_env(render_mode="human")
    env.reset()
    env.step({"agent_0": 0, "agent_1": 1})
    assert capsys.readouterr().out.splitlines() == [
        "step 0: last round start",
        "step 1: last round CD",
    ]


# ---------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: escape_room_parallel_env(1, 1), "n_agents"),
        (lambda: escape_room_parallel_env(3, 0), "min_at_lever"),
        (lambda: escape_room_parallel_env(3, 3), "min_at_lever"),
        (lambda: escape_room_parallel_env(2, 1, max_steps=0), "max_steps"),
        (lambda: escape_room_parallel_env(2, 1, randomize="yes"), "randomize"),
        (lambda: escape_room_parallel_env(2, 1, with_incentives=1), "with_incentives"),
        (lambda: escape_room_parallel_env(2, 1, render_mode="rgb_array"), "render_mode"),
        (lambda: ipd_parallel_env(max_steps=0), "max_steps"),
        (lambda: ipd_parallel_env(with_incentives=None), "with_incentives"),
        (lambda: ipd_parallel_env(render_mode="video"), "render_mode"),
    ],
)
def test_bad_arguments(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize(
    ("inc", "actions", "match"),
    [
        (False, {"agent_0": 0}, "missing"),
        (False, {"agent_0": 0, "agent_1": 0, "agent_7": 0}, "unknown"),
        (False, {"agent_0": 0, "agent_1": 3}, r"agent_1.*\{0, \.\.\., 2\}"),
        (False, {"agent_0": -1, "agent_1": 0}, "agent_0"),
        (False, {"agent_0": 1.0, "agent_1": 0}, "integer"),
        (False, {"agent_0": [0, 1], "agent_1": 0}, "integer scalar"),
        (True, {"agent_0": 0, "agent_1": 0}, "dict"),
        (True, {"agent_0": {"move": 0}, "agent_1": {"move": 0}}, "incentive"),
        (True, {"agent_0": {"move": 0, "incentive": np.zeros(3)},
                "agent_1": {"move": 0, "incentive": np.zeros(2)}}, r"agent_0.*shape \(2,\)"),
        (True, {"agent_0": {"move": 0, "incentive": np.array([0.0, np.nan])},
                "agent_1": {"move": 0, "incentive": np.zeros(2)}}, "NaN"),
    ],
)  # fmt: skip
def test_bad_actions(inc, actions, match):
    env = escape_room_parallel_env(2, 1, with_incentives=inc)
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(actions)
    assert env.agents == ["agent_0", "agent_1"]  # nothing happened


# --------------------------------------------------------------- TorchRL round trip
@pytest.mark.parametrize(
    "make",
    [
        lambda inc: escape_room_parallel_env(3, 2, with_incentives=inc),
        lambda inc: escape_room_parallel_env(4, 2, randomize=True, with_incentives=inc),
        lambda inc: ipd_parallel_env(max_steps=3, with_incentives=inc),
    ],
    ids=["ER32", "ER42-random", "IPD"],
)
@INCENTIVES
def test_torchrl_pettingzoo_wrapper_check_env_specs(make, inc):
    env = PettingZooWrapper(
        make(inc),
        use_mask=False,
        categorical_actions=True,
        group_map=MarlGroupMapType.ALL_IN_ONE_GROUP,
    )
    assert list(env.group_map) == ["agents"]
    check_env_specs(env, seed=0)
    td = env.rollout(8, break_when_any_done=False)  # auto-resets through the adapter
    assert td.get(("next", "agents", "reward")).shape == (8, len(env.group_map["agents"]), 1)


def test_torchrl_wrapper_reproduces_torch_env_rewards():
    """ER(2,1) lever + door through PettingZooWrapper(adapter): -1, +10, and done."""
    env = PettingZooWrapper(
        escape_room_parallel_env(2, 1, with_incentives=True),
        categorical_actions=True,
        group_map=MarlGroupMapType.ALL_IN_ONE_GROUP,
    )
    td = env.reset()
    td.set(("agents", "action", "move"), torch.tensor([L, D]))
    td.set(("agents", "action", "incentive"), torch.tensor([[0.0, 1.5], [0.25, 0.0]]))
    nxt = env.step(td).get("next")
    assert nxt.get(("agents", "reward")).flatten().tolist() == [-1.0, 10.0]
    assert nxt.get("terminated").item() and nxt.get("done").item()
    assert nxt.get(("agents", "info", "incentive_received")).tolist() == [0.25, 1.5]
    assert nxt.get(("agents", "observation")).tolist() == [
        [1, 0, 0, 0, 0, 1, 1.5],
        [0, 0, 1, 1, 0, 0, 0.25],
    ]
