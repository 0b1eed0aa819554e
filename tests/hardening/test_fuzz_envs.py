"""Property-based fuzzing of the TorchRL envs: random N, M, T, batch shapes, action and incentive
sequences and partial resets, checked step by step against an independent model of the rules
(docs/SCIENCE.md §1–2) written with plain Python loops.

Invariants: rewards in {-1, 0, 10} (IPD: the payoff table); ``done = terminated | truncated``;
never both terminated and truncated; ``1 <= step_count <= T`` after a step and 0 after a reset;
observation one-hots valid and in the documented order; the observed and reported "total given"
equal the cumulative off-diagonal incentives since the episode's reset; received / given are the
column / row sums; invalid inputs raise ``ValueError`` and leave the state untouched.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from _hardening_common import fuzz
from hypothesis import assume, given
from hypothesis import strategies as st
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv, IteratedPrisonersDilemmaEnv

LEVER, START, DOOR = 0, 1, 2
IPD_PAYOFF = {(0, 0): (-1.0, -1.0), (0, 1): (-3.0, 0.0), (1, 0): (0.0, -3.0), (1, 1): (-2.0, -2.0)}

batch_shapes = st.lists(st.integers(1, 3), min_size=0, max_size=2).map(tuple)
rooms = st.integers(2, 5).flatmap(lambda n: st.tuples(st.just(n), st.integers(1, n - 1)))


def _cells(batch: tuple[int, ...]):
    return list(itertools.product(*map(range, batch)))


def _step_input(batch, n, action, incentive):
    td = TensorDict({keys.ACTION: action}, batch_size=batch)
    if incentive is not None:
        td.set(keys.INCENTIVE, incentive)
    return td


def _draw_incentive(g, batch, n, kind: str):
    shape = (*batch, n, n)
    if kind == "none":
        return None
    if kind == "zero":
        return torch.zeros(shape)
    if kind == "huge":
        return torch.randn(shape, generator=g) * 1e6
    return torch.rand(shape, generator=g) * 3.0 - 0.5  # includes negative gifts and the diagonal


class ERModel:
    """The Escape Room rules, one room at a time, in plain Python (independent of rules.py)."""

    def __init__(self, n, m, t_max, batch, positions):
        self.n, self.m, self.t_max = n, m, t_max
        self.pos = {c: list(positions[c].tolist()) for c in _cells(batch)}
        self.given = {c: [[0.0] * n for _ in range(n)] for c in _cells(batch)}
        self.t = dict.fromkeys(_cells(batch), 0)

    def reset(self, cell, positions):
        self.pos[cell] = list(positions[cell].tolist())
        self.given[cell] = [[0.0] * self.n for _ in range(self.n)]
        self.t[cell] = 0

    def step(self, cell, action, incentive):
        a = [int(x) for x in action[cell].tolist()]
        door = sum(x == LEVER for x in a) >= self.m
        reward = []
        for i in range(self.n):
            if door and a[i] == DOOR:
                reward.append(10.0)
            elif a[i] == self.pos[cell][i]:
                reward.append(0.0)
            else:
                reward.append(-1.0)
        terminated = door and any(x == DOOR for x in a)
        self.pos[cell] = a
        self.t[cell] += 1
        if incentive is not None:
            inc = incentive[cell]
            for i in range(self.n):
                for j in range(self.n):
                    if i != j:
                        self.given[cell][i][j] += float(inc[i, j])
        truncated = self.t[cell] >= self.t_max and not terminated
        return reward, terminated, truncated, door

    def observation(self, cell):
        pos, given = self.pos[cell], self.given[cell]
        obs = []
        for i in range(self.n):
            order = [i] + [j for j in range(self.n) if j != i]
            row = []
            for j in order:
                row += [1.0 if pos[j] == p else 0.0 for p in range(3)]
            row += [given[i][j] for j in range(self.n) if j != i]
            obs.append(row)
        return obs


def _check_er_obs(env, model, obs, batch, n):
    assert obs.shape == (*batch, n, 4 * n - 1) and obs.dtype == torch.float32
    onehots = obs[..., : 3 * n].reshape(*batch, n, n, 3)
    assert bool(((onehots == 0) | (onehots == 1)).all()) and bool((onehots.sum(-1) == 1).all())
    for cell in _cells(batch):
        torch.testing.assert_close(obs[cell], torch.tensor(model.observation(cell)), rtol=1e-5, atol=1e-3)


@fuzz(max_examples=80)
@given(room=rooms, t_max=st.integers(1, 6), batch=batch_shapes, randomize=st.booleans(), data=st.data())
def test_escape_room_follows_its_rules_under_random_play_and_partial_resets(
    room, t_max, batch, randomize, data
):
    n, m = room
    env = EscapeRoomEnv(n, m, max_steps=t_max, randomize=randomize, batch_size=batch)
    env.set_seed(data.draw(st.integers(0, 2**31 - 1), label="env_seed"))
    td = env.reset()
    assert td["step_count"].eq(0).all() and not td["done"].any()
    model = ERModel(n, m, t_max, batch, env.state["position"])
    if not randomize:
        assert bool((env.state["position"] == START).all())
    _check_er_obs(env, model, td[keys.OBSERVATION], batch, n)
    g = torch.Generator().manual_seed(data.draw(st.integers(0, 2**31 - 1), label="play_seed"))
    done = torch.zeros(batch, dtype=torch.bool)
    current = td  # TorchRL's partial reset reads the entries it does not reset from its input
    for _ in range(data.draw(st.integers(1, 12), label="n_steps")):
        # every finished episode must be reset (plus some random others: partial resets)
        extra = torch.rand(batch, generator=g) < data.draw(st.sampled_from([0.0, 0.3]), label="p_reset")
        mask = done | extra
        if bool(mask.any()):
            reset_in = current.clone()
            reset_in.set("_reset", mask.unsqueeze(-1))
            out = env.reset(reset_in)
            for cell in _cells(batch):
                if bool(mask[cell]):
                    model.reset(cell, env.state["position"])
                    assert int(out["step_count"][cell]) == 0 and not bool(out["done"][cell])
                    if not randomize:
                        assert env.state["position"][cell].eq(START).all()
            _check_er_obs(env, model, out[keys.OBSERVATION], batch, n)
            done = done & ~mask
            current = out
        action = torch.randint(0, 3, (*batch, n), generator=g)
        kind = data.draw(st.sampled_from(["none", "zero", "rand", "huge"]), label="incentive")
        incentive = _draw_incentive(g, batch, n, kind)
        out = env.step(_step_input(batch, n, action, incentive))["next"]
        reward = out[keys.REWARD]
        assert reward.shape == (*batch, n, 1)
        assert bool(torch.isin(reward, torch.tensor([-1.0, 0.0, 10.0])).all())
        term, trunc, d = out["terminated"], out["truncated"], out["done"]
        assert bool((d == (term | trunc)).all()) and not bool((term & trunc).any())
        sc = out["step_count"]
        assert bool(((sc >= 1) & (sc <= t_max)).all())
        for cell in _cells(batch):
            r, te, tr, door = model.step(cell, action, incentive)
            assert reward[cell].flatten().tolist() == r
            assert bool(term[cell]) == te and bool(trunc[cell]) == tr
            assert int(sc[cell]) == model.t[cell]
            assert bool(out["door_open"][cell]) == door
            assert env.state["position"][cell].tolist() == model.pos[cell]
            assert bool((out[keys.TOTAL_GIVEN][cell].diagonal() == 0).all())
            torch.testing.assert_close(
                out[keys.TOTAL_GIVEN][cell],
                torch.tensor(model.given[cell]),
                rtol=1e-5,
                atol=1e-3 if kind != "huge" else 1.0,
            )
        if kind != "huge":  # (float32 sums of ±1e6 gifts: compared above with a looser tolerance)
            _check_er_obs(env, model, out[keys.OBSERVATION], batch, n)
        inc = torch.zeros(*batch, n, n) if incentive is None else incentive * (1 - torch.eye(n))
        torch.testing.assert_close(out["agents", "incentive_received"], inc.sum(-2).unsqueeze(-1))
        torch.testing.assert_close(out["agents", "incentive_given"], inc.sum(-1, keepdim=True))
        done = d.reshape(batch)
        current = out


@fuzz(max_examples=40)
@given(t_max=st.integers(1, 7), batch=batch_shapes, data=st.data())
def test_ipd_follows_its_rules_under_random_play_and_partial_resets(t_max, batch, data):
    env = IteratedPrisonersDilemmaEnv(max_steps=t_max, batch_size=batch)
    td = env.reset()
    assert bool((td[keys.OBSERVATION][..., 4] == 1).all())
    g = torch.Generator().manual_seed(data.draw(st.integers(0, 2**31 - 1)))
    t = torch.zeros(batch, dtype=torch.int64)
    state = torch.full(batch, 4)
    current = td
    for _ in range(data.draw(st.integers(1, 12))):
        mask = (t >= t_max) | (torch.rand(batch, generator=g) < 0.2)
        if bool(mask.any()):
            reset_in = current.clone()
            reset_in.set("_reset", mask.unsqueeze(-1))
            current = out = env.reset(reset_in)
            t, state = torch.where(mask, 0, t), torch.where(mask, 4, state)
            assert bool((out[keys.OBSERVATION].argmax(-1) == state.unsqueeze(-1)).all())
        action = torch.randint(0, 2, (*batch, 2), generator=g)
        current = out = env.step(_step_input(batch, 2, action, None))["next"]
        t = t + 1
        for cell in _cells(batch):
            a0, a1 = (int(x) for x in action[cell].tolist())
            assert tuple(out[keys.REWARD][cell].flatten().tolist()) == IPD_PAYOFF[(a0, a1)]
            assert not bool(out["terminated"][cell])
            assert bool(out["truncated"][cell]) == (int(t[cell]) >= t_max) == bool(out["done"][cell])
            assert int(out["step_count"][cell]) == int(t[cell])
        state = 2 * action[..., 0] + action[..., 1]
        obs = out[keys.OBSERVATION]
        assert bool((obs.sum(-1) == 1).all()) and bool((obs.argmax(-1) == state.unsqueeze(-1)).all())


@fuzz(max_examples=60)
@given(room=rooms, batch=batch_shapes, data=st.data())
def test_invalid_actions_and_incentives_are_errors_that_change_nothing(room, batch, data):
    n, m = room
    env = EscapeRoomEnv(n, m, batch_size=batch)
    env.reset()
    before = {k: v.clone() for k, v in env.state.items()}
    bad = data.draw(
        st.sampled_from(
            ["too_high", "negative", "float", "bool", "shape", "inc_nan", "inc_inf", "inc_shape", "missing"]
        )
    )
    action = torch.ones((*batch, n), dtype=torch.int64)
    incentive = None
    if bad == "too_high":
        action[(0,) * len(batch)] = torch.tensor([3 + data.draw(st.integers(0, 10**6))] * n)
    elif bad == "negative":
        action[(0,) * len(batch)] = -data.draw(st.integers(1, 10**6))
    elif bad == "float":
        action = action.float()
    elif bad == "bool":
        action = action.bool()
    elif bad == "shape":
        action = torch.ones((*batch, n + data.draw(st.integers(1, 3))), dtype=torch.int64)
    elif bad in ("inc_nan", "inc_inf"):
        incentive = torch.zeros((*batch, n, n))
        incentive[(0,) * len(batch)][0, 1] = math.nan if bad == "inc_nan" else -math.inf
    elif bad == "inc_shape":
        incentive = torch.zeros((*batch, n, n + 1))
    td = TensorDict({}, batch_size=batch)
    if bad != "missing":
        td.set(keys.ACTION, action)
    if incentive is not None:
        td.set(keys.INCENTIVE, incentive)
    with pytest.raises((ValueError, KeyError)) as info:
        env.step(td)
    text = str(info.value)
    assert ("action" in text) or ("incentive" in text), text
    for k, v in env.state.items():
        assert torch.equal(v, before[k]), k


@fuzz(max_examples=20)
@given(
    room=rooms, t_max=st.integers(1, 6), batch=st.lists(st.integers(1, 4), min_size=1, max_size=2).map(tuple)
)
def test_rollouts_with_auto_reset_keep_the_invariants(room, t_max, batch):
    n, m = room
    assume(math.prod(batch) <= 8)
    env = EscapeRoomEnv(n, m, max_steps=t_max, batch_size=batch)
    g = torch.Generator().manual_seed(n * 100 + m * 10 + t_max)

    def policy(td):
        td.set(keys.ACTION, torch.randint(0, 3, (*batch, n), generator=g))
        td.set(keys.INCENTIVE, torch.rand((*batch, n, n), generator=g))
        return td

    ro = env.rollout(3 * t_max, policy, break_when_any_done=False)
    nxt = ro["next"]
    assert bool(torch.isin(nxt[keys.REWARD], torch.tensor([-1.0, 0.0, 10.0])).all())
    assert bool((nxt["done"] == (nxt["terminated"] | nxt["truncated"])).all())
    assert not bool((nxt["terminated"] & nxt["truncated"]).any())
    sc = nxt["step_count"]
    assert bool(((sc >= 1) & (sc <= t_max)).all())
    # after every done, the next step starts a new episode: its step count is 1
    d = nxt["done"].squeeze(-1)
    assert bool((sc.squeeze(-1)[..., 1:][d[..., :-1]] == 1).all())
    # "total given" seen by agent i = its off-diagonal gifts summed since the episode's start
    inc = ro[keys.INCENTIVE] * (1 - torch.eye(n))
    total = torch.zeros((*batch, n, n))
    for s in range(ro.shape[-1]):
        total = total + inc[..., s, :, :]
        torch.testing.assert_close(nxt[keys.TOTAL_GIVEN][..., s, :, :] * (1 - torch.eye(n)), total)
        total = torch.where(d[..., s, None, None], torch.zeros_like(total), total)
