"""The env registry: one table of kinds, both builders, lazy pybullet, the old import path."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from pimbot_rl.envs import EscapeRoomCore, EscapeRoomEnv, IPDCore, IteratedPrisonersDilemmaEnv
from pimbot_rl.envs.games import KIND_GAMES
from pimbot_rl.envs.registry import _CLASSES, make_core, make_env

_has_pybullet = importlib.util.find_spec("pybullet") is not None


def test_the_registry_builds_every_kind_of_the_games_table():
    assert set(_CLASSES) == set(KIND_GAMES)


@pytest.mark.parametrize("make", [make_core, make_env])
def test_unknown_kind_names_the_accepted_ones(make):
    with pytest.raises(
        ValueError, match=r"unknown env kind 'nope'; accepted: escape_room, ipd, bullet_escape_room"
    ):
        make("nope")


def test_abstract_kinds_take_their_arguments():
    core = make_core("escape_room", n_agents=3, min_at_lever=2, max_steps=4, randomize=True)
    assert type(core) is EscapeRoomCore and (core.n_agents, core.min_at_lever, core.max_steps) == (3, 2, 4)
    assert core.randomize and core.game is KIND_GAMES["escape_room"]
    env = make_env("escape_room", batch_size=(2,), n_agents=3, min_at_lever=2, max_steps=4)
    assert type(env) is EscapeRoomEnv and env.batch_size == (2,) and env.min_at_lever == 2
    # the IPD has fixed players: N, M and randomize are not its arguments
    ipd = make_core("ipd", n_agents=5, min_at_lever=3, max_steps=7)
    assert type(ipd) is IPDCore and (ipd.n_agents, ipd.max_steps) == (2, 7)
    env = make_env("ipd", batch_size=3, max_steps=7)
    assert type(env) is IteratedPrisonersDilemmaEnv and env.max_steps == 7
    with pytest.raises(TypeError, match="unexpected keyword argument 'speed'"):
        make_env("escape_room", options={"speed": 1})


def test_importing_the_envs_does_not_import_pybullet():
    code = "import sys, pimbot_rl.envs, pimbot_rl.envs.registry; assert 'pybullet' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.skipif(not _has_pybullet, reason="pybullet is not installed")
def test_robot_room_kind_and_old_import_path():
    from pimbot_rl.envs import BulletEscapeRoomCore, BulletEscapeRoomEnv, bullet, bullet_room

    core = make_core("bullet_escape_room", n_agents=3, min_at_lever=1, options={"layout": "triangle"})
    assert type(core) is BulletEscapeRoomCore and isinstance(core, EscapeRoomCore)
    assert core.layout_name == "triangle" and core.game is KIND_GAMES["bullet_escape_room"]
    env = make_env("bullet_escape_room", options={"max_speed": 0.3})
    assert type(env) is BulletEscapeRoomEnv and env.core.max_speed == 0.3
    env.close()
    # scripts that import pimbot_rl.envs.bullet_room get the very same objects
    old_names = [
        *bullet_room.__all__,
        "ROBOT_URDF",
        "WHEEL_RADIUS",
        "WHEEL_TRACK",
        "ROBOT_RADIUS",
        "robot_urdf_path",
    ]
    for name in old_names:
        assert getattr(bullet_room, name) is getattr(bullet, name), name


@pytest.mark.parametrize("name", ["er_2_1", "er_3_2", "er_4_2", "er_4_3", "ipd"])
def test_every_abstract_preset_builds_by_name_as_the_cli_composes_it(name):
    """Bug (fixed): ``make_env("er_2_1")`` said "unknown env kind"."""
    from pimbot_rl import make_env as top_level
    from pimbot_rl.config.compose import compose_config
    from pimbot_rl.envs.registry import presets

    assert name in presets()
    env = top_level(name, batch_size=(3, 2))
    e = compose_config([f"env={name}", "run_dir=unused"]).env
    assert env.batch_size == (3, 2) and env.n_agents == e.n_agents and env.max_steps == e.max_steps
    assert env.group_map == {"agents": [f"agent_{i}" for i in range(e.n_agents)]}
    if e.game_info.has_lever:
        assert env.core.min_at_lever == e.min_at_lever


def test_a_preset_takes_overrides_and_refuses_unknown_options():
    env = make_env("er_4_2", batch_size=2, min_at_lever=3, max_steps=7)
    assert (env.n_agents, env.core.min_at_lever, env.max_steps) == (4, 3, 7)
    with pytest.raises(
        TypeError, match=r"unexpected keyword argument 'speed' \(the options of escape_room: none\)"
    ):
        make_env("er_2_1", speed=1)
    with pytest.raises(ValueError, match="or a preset: bullet_er_2_1, bullet_er_4_2"):
        make_env("er_5_9")


@pytest.mark.skipif(not _has_pybullet, reason="needs pybullet")
def test_a_robot_preset_merges_its_options_with_the_overrides():
    env = make_env("bullet_er_2_1", batch_size=1, layout="triangle")
    assert env.core.n_agents == 2 and type(env).__name__ == "BulletEscapeRoomEnv"
    env.close()
