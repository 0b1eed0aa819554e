"""Parity of the pybullet Escape Room with the abstract one (same rules, physical moves).

For every joint action from the start state, and for random action sequences from random
start states, the robot room's zones, rewards, door and done flags must equal those of
:class:`~pimbot_rl.envs.EscapeRoomEnv` whenever no robot collided or was blocked. How often a
collision happened, and how often it changed the outcome, is printed (run with ``-s``).
"""

from __future__ import annotations

import importlib.util
import itertools

import pytest
import torch

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("pybullet") is None, reason="pybullet is not installed"
)

from pimbot_rl import keys  # noqa: E402
from pimbot_rl.envs import EscapeRoomEnv  # noqa: E402

BulletEscapeRoomEnv = pytest.importorskip("pimbot_rl.envs.bullet").BulletEscapeRoomEnv

ROOMS = [(2, 1), (3, 2), (4, 2), (4, 3)]
LAYOUTS = ["lanes", "triangle"]
#: the presets held to parity: the default, the fastest Bullet one and the planar model
PHYSICS = ["fast", "lite", "planar"]
OUTCOME = (keys.POSITION, keys.REWARD, keys.TERMINATED, keys.DONE, keys.DOOR_OPEN)


def _step(env, td, action):
    td = td.clone()
    td.set(keys.ACTION, action)
    return env.step(td).get("next")


def _same_outcome(a, b) -> torch.Tensor:
    """``[B]`` bool: every outcome key equal in room b."""
    same = torch.ones(a.batch_size, dtype=torch.bool)
    for key in OUTCOME:
        x, y = a.get(key), b.get(key)
        same &= (x == y).reshape(*a.batch_size, -1).all(-1)
    return same


def _disturbed(env, nxt) -> torch.Tensor:
    """``[B]`` bool: some robot of the room came into contact range or missed its zone."""
    collided = torch.as_tensor(env.core.last_step_info["collided"]).reshape(*env.batch_size, -1)
    blocked = nxt.get(keys.BLOCKED).reshape(*env.batch_size, -1)
    return collided.any(-1) | blocked.any(-1)


@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("n, m", ROOMS)
def test_every_joint_action_from_the_start(n, m, layout, physics):
    actions = torch.tensor(list(itertools.product(range(3), repeat=n)))
    batch = (len(actions),)
    robots = BulletEscapeRoomEnv(n, m, batch_size=batch, layout=layout, physics=physics)
    abstract = EscapeRoomEnv(n, m, batch_size=batch)
    got = _step(robots, robots.reset(), actions)
    want = _step(abstract, abstract.reset(), actions)
    same, disturbed = _same_outcome(got, want), _disturbed(robots, got)
    print(
        f"\nparity ER({n},{m}) {layout} {physics}, every joint action from the start: "
        f"{int(same.sum())}/{len(actions)} equal; {int(disturbed.sum())} with a collision or "
        f"block, {int((disturbed & ~same).sum())} of them changed the outcome"
    )
    assert same[~disturbed].all(), actions[~disturbed & ~same].tolist()
    if layout == "lanes":  # every robot drives in its own lane: the abstract game exactly
        assert same.all() and not disturbed.any()


@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("n, m", ROOMS)
def test_random_action_sequences_from_random_starts(n, m, layout, physics):
    n_rooms, n_steps = 16, 5
    robots = BulletEscapeRoomEnv(n, m, randomize=True, batch_size=(n_rooms,), layout=layout, physics=physics)
    abstract = EscapeRoomEnv(n, m, randomize=True, batch_size=(n_rooms,))
    robots.set_seed(3)
    abstract.set_seed(3)
    got, want = robots.reset(), abstract.reset()
    assert torch.equal(got[keys.POSITION], want[keys.POSITION])
    gen = torch.Generator().manual_seed(11)
    in_sync = torch.ones(n_rooms, dtype=torch.bool)  # zones still equal to the abstract room's
    compared = disturbed_steps = changed = 0
    for _ in range(n_steps):
        action = torch.randint(0, 3, (n_rooms, n), generator=gen)
        got, want = _step(robots, got, action), _step(abstract, want, action)
        same, disturbed = _same_outcome(got, want), _disturbed(robots, got)
        assert same[in_sync & ~disturbed].all()
        compared += int(in_sync.sum())
        disturbed_steps += int((in_sync & disturbed).sum())
        changed += int((in_sync & disturbed & ~same).sum())
        in_sync &= same
    print(
        f"\nparity ER({n},{m}) {layout} {physics}, {n_rooms} random {n_steps}-step sequences: "
        f"{compared} room-steps compared, {disturbed_steps} with a collision or block, "
        f"{changed} of them changed the outcome; {int(in_sync.sum())}/{n_rooms} rooms in sync"
    )
    if layout == "lanes":
        assert disturbed_steps == 0 and bool(in_sync.all())
