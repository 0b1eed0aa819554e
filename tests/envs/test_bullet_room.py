"""Unit tests of the pybullet Escape Room (pimbot_rl/envs/bullet/).

Small rooms and few steps throughout: one moving step costs ~5 ms of wall time per room.
"""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("pybullet") is None, reason="pybullet is not installed"
)

from pimbot_rl import keys  # noqa: E402
from pimbot_rl.envs import EscapeRoomEnv, rules  # noqa: E402

bullet = pytest.importorskip("pimbot_rl.envs.bullet")
from pimbot_rl.envs.bullet import layout  # noqa: E402
from pimbot_rl.envs.bullet.recording import has_ffmpeg  # noqa: E402

BulletEscapeRoomCore = bullet.BulletEscapeRoomCore
BulletEscapeRoomEnv = bullet.BulletEscapeRoomEnv
record_episode = bullet.record_episode

CPU = torch.device("cpu")


def _act(env, td, action):
    """Step ``env`` from ``td`` with ``action``; returns (step td, next root td)."""
    td = td.clone()
    td.set(
        keys.ACTION, torch.as_tensor(action, dtype=torch.int64).expand(*env.batch_size, env.n_agents).clone()
    )
    out = env.step(td)
    return out, out.get("next")


# --------------------------------------------------------------------------- the robot
def test_urdf_ships_with_the_package_and_matches_the_controller_constants():
    path = layout.robot_urdf_path()
    assert path.is_file() and path.suffix == ".urdf"
    core = BulletEscapeRoomCore(2, 1)
    core.reset(None, None, CPU, None, torch.Size([]))
    c, body = core.world.client, core.world.robot_ids[0]
    names = [c.getJointInfo(body, j)[1].decode() for j in core.world.wheels]
    assert names == ["left_wheel_joint", "right_wheel_joint"]
    # wheel radius, track and body radius used by the controller are those of the URDF
    import xml.etree.ElementTree as ET

    robot = ET.parse(path).getroot()
    radius = {
        link.get("name"): float(link.find("collision/geometry/cylinder").get("radius"))
        for link in robot.iter("link")
        if link.find("collision/geometry/cylinder") is not None
    }
    assert radius["left_wheel"] == radius["right_wheel"] == layout.WHEEL_RADIUS
    assert radius["base_link"] == layout.ROBOT_RADIUS
    y = {j.get("name"): float(j.find("origin").get("xyz").split()[1]) for j in robot.iter("joint")}
    assert y["left_wheel_joint"] - y["right_wheel_joint"] == pytest.approx(layout.WHEEL_TRACK)
    total_mass = sum(c.getDynamicsInfo(body, j)[0] for j in range(-1, c.getNumJoints(body)))
    assert 0.8 < total_mass < 1.3  # TurtleBot3 Burger: 1 kg
    # a parked robot rests at the spawn height
    z = c.getBasePositionAndOrientation(body)[0][2]
    assert z == pytest.approx(layout.SPAWN_HEIGHT, abs=1e-3)


# ------------------------------------------------------------------------------- specs
@pytest.mark.parametrize("batch_size", [(), (1,), (4,)])
def test_check_env_specs(batch_size):
    from torchrl.envs.utils import check_env_specs

    env = BulletEscapeRoomEnv(2, 1, batch_size=batch_size)
    check_env_specs(env, seed=0)


def test_same_keys_and_shapes_as_the_abstract_env_plus_the_robot_extras():
    env = BulletEscapeRoomEnv(3, 2, batch_size=(2,))
    ref = EscapeRoomEnv(3, 2, batch_size=(2,))
    extra = {keys.ENERGY, keys.DISTANCE, keys.BLOCKED, keys.COLLIDED}
    obs_keys = set(env.full_observation_spec.keys(True, True))
    assert obs_keys == set(ref.full_observation_spec.keys(True, True)) | extra
    for key in ref.full_observation_spec.keys(True, True):
        assert env.full_observation_spec[key] == ref.full_observation_spec[key], key
    assert env.full_action_spec == ref.full_action_spec
    assert env.full_reward_spec == ref.full_reward_spec
    assert env.full_done_spec == ref.full_done_spec
    td = env.reset()
    assert td[keys.OBSERVATION].shape == (2, 3, 11)
    assert td[keys.ENERGY].shape == td[keys.DISTANCE].shape == (2, 3, 1)
    assert td[keys.BLOCKED].dtype == torch.bool
    assert "BulletEscapeRoomEnv(n_agents=3" in repr(env) and env.optimum == 8.0


# ---------------------------------------------------------------------------- dynamics
def test_optimal_joint_action_opens_the_door_and_terminates():
    env = BulletEscapeRoomEnv(2, 1)
    td = env.reset()
    _, nxt = _act(env, td, [0, 2])
    assert nxt[keys.REWARD].flatten().tolist() == [-1.0, 10.0]
    assert nxt[keys.POSITION].tolist() == [0, 2]
    assert nxt[keys.TERMINATED].item() and nxt[keys.DONE].item()
    assert nxt[keys.DOOR_OPEN].item()
    assert not nxt[keys.BLOCKED].any()
    expected = rules.escape_room_observation(torch.tensor([0, 2]), torch.zeros(2, 2))
    assert torch.equal(nxt[keys.OBSERVATION], expected)


def test_energy_and_distance_positive_when_moving_and_zero_when_staying():
    env = BulletEscapeRoomEnv(2, 1)
    td = env.reset()
    _, nxt = _act(env, td, [0, 1])  # robot 0 drives to the lever, robot 1 stays
    energy, distance = nxt[keys.ENERGY].flatten(), nxt[keys.DISTANCE].flatten()
    spacing = 0.6
    assert energy[0] > 0.1 and distance[0] == pytest.approx(spacing, abs=0.05)
    assert energy[1] < 1e-6 and distance[1] < 1e-4
    # the robot really is at its slot of the lever zone, facing along its lane
    pose = env.state["pose"]
    slot = torch.as_tensor(env.core.layout.slot[0, 0], dtype=torch.float32)
    assert torch.dist(pose[0, :2], slot) < 3 * env.core.arrive_tolerance
    assert abs(math.sin(pose[0, 2].item())) < 0.1


def test_blocked_robot_counts_as_still_in_the_zone_it_left():
    # 0.7 s of driving takes the robots out of the start zone but not into another zone.
    env = BulletEscapeRoomEnv(2, 1, max_drive_time=0.7)
    td = env.reset()
    _, nxt = _act(env, td, [0, 2])
    assert nxt[keys.BLOCKED].flatten().tolist() == [True, True]
    assert nxt[keys.POSITION].tolist() == [1, 1]  # still counted at the start
    assert nxt[keys.REWARD].flatten().tolist() == [0.0, 0.0]  # "stayed"
    assert not nxt[keys.DOOR_OPEN].item() and not nxt[keys.TERMINATED].item()
    assert (nxt[keys.DISTANCE] > 0.05).all()  # but they did drive, and used energy
    local = env.state["pose"][:, :2].numpy()
    assert (env.core.layout.zone_of(local) == -1).all()  # physically between zones
    # the next step (with time enough) drives on from where the robots really are
    env.core.max_ticks = 120
    _, nxt = _act(env, nxt, [0, 2])
    assert nxt[keys.POSITION].tolist() == [0, 2]


def test_robots_that_cross_paths_collide_in_the_triangle_layout():
    core = BulletEscapeRoomCore(2, 1, layout="triangle")
    state = core.reset(None, None, CPU, None, torch.Size([2]))
    # room 0: robot 0 (left) to the door (right), robot 1 (right) to the lever: paths cross.
    state, out = core.step(state, torch.tensor([[2, 0], [0, 2]]), torch.zeros(2, 2, 2))
    collided = core.last_step_info["collided"].reshape(2, 2)
    assert collided[0].all() and not collided[1].any()
    assert torch.equal(out.extras[keys.COLLIDED].reshape(2, 2), torch.as_tensor(collided))


def test_lanes_layout_never_collides():
    core = BulletEscapeRoomCore(3, 1)
    state = core.reset(None, None, CPU, None, torch.Size([3]))
    for action in ([[0, 2, 2], [2, 0, 1], [1, 1, 0]], [[2, 0, 0], [0, 2, 2], [2, 2, 2]]):
        state, out = core.step(state, torch.tensor(action), torch.zeros(3, 3, 3))
        assert not core.last_step_info["collided"].any()
        assert not out.extras[keys.BLOCKED].any()
        assert torch.equal(state["position"], torch.tensor(action))


def test_incentives_update_total_given_and_observation():
    env = BulletEscapeRoomEnv(2, 1)
    td = env.reset()
    td = td.clone()
    td.set(keys.ACTION, torch.tensor([1, 1]))
    td.set(keys.INCENTIVE, torch.tensor([[5.0, 0.5], [0.25, 9.0]]))  # diagonal ignored
    nxt = env.step(td)["next"]
    assert nxt[keys.TOTAL_GIVEN].tolist() == [[0.0, 0.5], [0.25, 0.0]]
    assert nxt[keys.INCENTIVE_RECEIVED].flatten().tolist() == [0.25, 0.5]
    assert nxt[keys.OBSERVATION][:, -1].tolist() == [0.5, 0.25]


# ------------------------------------------------------------------ resets and batches
def test_partial_reset_teleports_only_the_masked_rooms():
    env = BulletEscapeRoomEnv(2, 1, batch_size=(3,))
    td = env.reset()
    _, nxt = _act(env, td, [[0, 0], [2, 1], [0, 0]])
    before = env.state
    poses = env.core.world.local_poses().copy()
    reset_td = nxt.clone()
    reset_td.set(keys.RESET, torch.tensor([[True], [False], [False]]))
    out = env.reset(reset_td)
    after = env.state
    assert out[keys.POSITION].tolist() == [[1, 1], [2, 1], [0, 0]]
    assert out[keys.STEP_COUNT].flatten().tolist() == [0, 1, 1]
    new_poses = env.core.world.local_poses()
    start = env.core.layout.slot[rules.START]
    np.testing.assert_allclose(new_poses[0, :, :2], start, atol=1e-6)
    np.testing.assert_array_equal(new_poses[1:], poses[1:])  # untouched rooms did not move
    assert torch.equal(after["t"], torch.tensor([0, 1, 1]))
    assert torch.equal(after["position"][1:], before["position"][1:])
    # and the batch steps on normally
    _, nxt = _act(env, out, [[0, 2], [1, 1], [0, 2]])  # room 2: robot 0 stays at the lever
    assert nxt[keys.TERMINATED].flatten().tolist() == [True, False, True]


def test_rollout_resets_finished_rooms_automatically():
    env = BulletEscapeRoomEnv(2, 1, max_steps=2, batch_size=(2,))
    ro = env.rollout(5, break_when_any_done=False)
    assert ro.batch_size == (2, 5)
    steps = ro["next", keys.STEP_COUNT].squeeze(-1)
    assert (steps <= 2).all() and (steps == 1).sum() >= 4


def test_batched_rooms_equal_separate_rooms():
    actions = [[[0, 2], [2, 0], [1, 0]], [[2, 1], [0, 0], [2, 2]]]
    env = BulletEscapeRoomEnv(2, 1, batch_size=(3,))
    td = env.reset()
    batched = []
    for a in actions:
        _, td = _act(env, td, a)
        batched.append(td)
    for room in range(3):
        single = BulletEscapeRoomEnv(2, 1)
        td = single.reset()
        for k, a in enumerate(actions):
            _, td = _act(single, td, a[room])
            ref = batched[k]
            for key in (keys.POSITION, keys.REWARD, keys.TERMINATED, keys.BLOCKED):
                assert torch.equal(td[key], ref[key][room]), (room, k, key)
            for key in (keys.ENERGY, keys.DISTANCE):
                torch.testing.assert_close(td[key], ref[key][room], rtol=1e-4, atol=1e-6)


def test_core_supports_two_dimensional_batches_like_a_trainer_uses():
    core = BulletEscapeRoomCore(2, 1)
    gen = torch.Generator().manual_seed(0)
    state = core.reset(None, None, CPU, gen, torch.Size([2, 3]))
    assert core.world.n_rooms == 6 and state["position"].shape == (2, 3, 2)
    action = torch.tensor([[0, 2], [1, 1], [2, 0]]).expand(2, 3, 2)
    state, out = core.step(state, action, torch.zeros(2, 3, 2, 2))
    assert out.reward.shape == (2, 3, 2) and out.terminated.shape == (2, 3)
    assert out.extras[keys.ENERGY].shape == (2, 3, 2, 1)
    assert torch.equal(state["position"], action)
    assert core.observe(state).shape == (2, 3, 2, 7)
    # a reset with another batch shape rebuilds the world
    state = core.reset(None, None, CPU, gen, torch.Size([4]))
    assert core.world.n_rooms == 4 and state["t"].shape == (4,)


def test_randomize_draws_like_the_abstract_env_and_places_robots_there():
    env = BulletEscapeRoomEnv(3, 1, randomize=True, batch_size=(6,))
    ref = EscapeRoomEnv(3, 1, randomize=True, batch_size=(6,))
    env.set_seed(7)
    ref.set_seed(7)
    pos, ref_pos = env.reset()[keys.POSITION], ref.reset()[keys.POSITION]
    assert torch.equal(pos, ref_pos) and len(set(pos.flatten().tolist())) > 1
    local = env.core.world.local_poses()[..., :2]
    assert np.array_equal(env.core.layout.zone_of(local), pos.numpy())


def test_two_envs_coexist_in_one_process():
    a, b = BulletEscapeRoomEnv(2, 1), BulletEscapeRoomEnv(2, 1)
    assert a.core.world.client._client != b.core.world.client._client
    ta, tb = a.reset(), b.reset()
    _, na = _act(a, ta, [0, 2])
    _, nb = _act(b, tb, [1, 1])
    assert na[keys.POSITION].tolist() == [0, 2] and nb[keys.POSITION].tolist() == [1, 1]
    a.close()
    _, nb = _act(b, nb, [2, 0])
    assert nb[keys.POSITION].tolist() == [2, 0]


# ------------------------------------------------------------------------- env presets
@pytest.mark.parametrize("room", ["er_2_1", "er_4_2", "er_4_3"])
def test_every_robot_room_preset_is_its_abstract_room_with_robots(room):
    """A policy trained in ``er_N_M`` is evaluated (and fine-tuned) in ``bullet_er_N_M``."""
    import importlib.resources

    import yaml

    from pimbot_rl.envs.registry import make_core

    env_dir = importlib.resources.files("pimbot_rl") / "configs" / "env"
    abstract = yaml.safe_load((env_dir / f"{room}.yaml").read_text())
    robots = yaml.safe_load((env_dir / f"bullet_{room}.yaml").read_text())
    assert robots["name"] == f"bullet_{room}" and robots["kind"] == "bullet_escape_room"
    same = ("n_agents", "min_at_lever", "max_steps", "randomize", "reference")
    assert {k: robots[k] for k in same} == {k: abstract[k] for k in same}
    core = make_core(robots["kind"], **{k: robots[k] for k in same[:4]}, options=robots["options"])
    assert (core.n_agents, core.min_at_lever, core.layout_name) == (
        abstract["n_agents"],
        abstract["min_at_lever"],
        "lanes",
    )


# ------------------------------------------------------------ physics presets and stopping
def test_physics_presets_set_the_options_and_explicit_options_win():
    from pimbot_rl.envs.bullet.core import PHYSICS_PRESETS

    v0 = BulletEscapeRoomCore(2, 1, physics="v0")
    assert (v0.time_step, v0.control_substeps, v0.solver_iterations) == (1 / 20, 1, 10)
    assert not v0.stop_idle_rooms and v0.world.eager_visuals and v0.max_ticks == 120
    fast = BulletEscapeRoomCore(2, 1)
    assert fast.physics == "fast" and fast.stop_idle_rooms and not fast.world.eager_visuals
    assert fast.time_step == PHYSICS_PRESETS["fast"]["time_step"] and fast.max_ticks == 90
    mixed = BulletEscapeRoomCore(2, 1, physics="v0", time_step=0.1, control_substeps=2)
    assert mixed.control_period == pytest.approx(0.2) and mixed.max_ticks == 30 and not mixed.stop_idle_rooms
    with pytest.raises(ValueError, match="physics must be one of"):
        BulletEscapeRoomCore(2, 1, physics="slow")
    with pytest.raises(ValueError, match="stop_idle_rooms must be a bool"):
        BulletEscapeRoomCore(2, 1, stop_idle_rooms=1)


def test_lite_preset_filters_collisions_and_uses_sphere_wheels():
    from pimbot_rl.envs.bullet.core import PHYSICS_PRESETS

    lite = BulletEscapeRoomCore(2, 1, physics="lite")
    assert lite.time_step == PHYSICS_PRESETS["lite"]["time_step"] == 1 / 12 and lite.stop_idle_rooms
    assert lite.world.collision_filter and lite.world.wheel_shape == "sphere"
    for name in ("v0", "fast"):  # the older presets keep Bullet's default robot and groups
        core = BulletEscapeRoomCore(2, 1, physics=name)
        assert not core.world.collision_filter and core.world.wheel_shape == "cylinder"
    state = lite.reset(None, None, CPU, None, torch.Size([2]))
    c, body = lite.world.client, lite.world.robot_ids[0]
    shapes = {j: c.getCollisionShapeData(body, j)[0][2] for j in lite.world.wheels}
    assert set(shapes.values()) == {c.GEOM_SPHERE}
    state, out = lite.step(state, torch.tensor([[0, 2], [1, 1]]), torch.zeros(2, 2, 2))
    assert state["position"].tolist() == [[0, 2], [1, 1]] and not out.extras[keys.BLOCKED].any()
    # a frozen room gets its filter groups back when thawed, and drives as before
    state, out = lite.step(state, torch.tensor([[0, 2], [0, 2]]), torch.zeros(2, 2, 2))
    assert lite.world.frozen.tolist() == [True, False]
    state, out = lite.step(state, torch.tensor([[1, 1], [0, 2]]), torch.zeros(2, 2, 2))
    assert state["position"].tolist() == [[1, 1], [0, 2]] and not out.extras[keys.BLOCKED].any()
    with pytest.raises(ValueError, match="wheel_shape must be one of"):
        BulletEscapeRoomCore(2, 1, physics="lite", wheel_shape="box")
    with pytest.raises(ValueError, match="needs collision_filter=True"):
        BulletEscapeRoomCore(2, 1, wheel_shape="sphere")
    with pytest.raises(ValueError, match="collision_filter must be a bool"):
        BulletEscapeRoomCore(2, 1, collision_filter=1)
    env = BulletEscapeRoomEnv(2, 1, physics="lite")  # (what env.options.physics=lite passes)
    assert env.core.physics == "lite"


def test_a_room_stops_on_its_own_and_does_not_wait_for_the_batch():
    # room 0: one short move; room 1: a long one (lever -> door); room 2: nobody moves
    core = BulletEscapeRoomCore(2, 1)
    state = core.reset(None, None, CPU, None, torch.Size([3]))
    state, _ = core.step(state, torch.tensor([[0, 1], [0, 1], [1, 1]]), torch.zeros(3, 2, 2))
    state, out = core.step(state, torch.tensor([[0, 2], [2, 1], [1, 1]]), torch.zeros(3, 2, 2))
    info = core.last_step_info
    ticks = info["room_ticks"]
    assert ticks[1] == info["ticks"] and 0 < ticks[0] < ticks[1] - 10 and ticks[2] == 0
    assert core.world.frozen.tolist() == [True, False, True]  # the last room to finish stays in
    alone = BulletEscapeRoomCore(2, 1)
    s = alone.reset(None, None, CPU, None, torch.Size([]))
    s, _ = alone.step(s, torch.tensor([0, 1]), torch.zeros(2, 2))
    s, one = alone.step(s, torch.tensor([0, 2]), torch.zeros(2, 2))
    # the short room's result is the one it has alone (no other room's ticks in it)
    assert torch.equal(state["pose"][0], s["pose"])
    assert torch.equal(out.extras[keys.ENERGY][0], one.extras[keys.ENERGY])
    # frozen rooms are thawed when their robots drive again, and they drive as before
    state, out = core.step(state, torch.tensor([[1, 1], [1, 1], [2, 0]]), torch.zeros(3, 2, 2))
    assert state["position"].tolist() == [[1, 1], [1, 1], [2, 0]] and not out.extras[keys.BLOCKED].any()


def test_v0_drives_every_room_until_the_whole_batch_has_settled():
    core = BulletEscapeRoomCore(2, 1, physics="v0")
    state = core.reset(None, None, CPU, None, torch.Size([2]))
    state, _ = core.step(state, torch.tensor([[0, 1], [0, 2]]), torch.zeros(2, 2, 2))
    assert (core.last_step_info["room_ticks"] == core.last_step_info["ticks"]).all()
    assert not core.world.frozen.any()


def test_step_live_skips_the_rooms_whose_episode_has_ended():
    core = BulletEscapeRoomCore(2, 1)
    state = core.reset(None, None, CPU, None, torch.Size([2]))
    action = torch.tensor([[0, 2], [0, 2]])
    pose = state["pose"].clone()
    state, out = core.step_live(state, action, torch.zeros(2, 2, 2), torch.tensor([True, False]))
    assert state["position"].tolist() == [[0, 2], [1, 1]]  # room 1 counts as everyone staying
    assert out.reward.tolist() == [[-1.0, 10.0], [0.0, 0.0]]
    assert torch.equal(state["pose"][1], pose[1]) and (out.extras[keys.ENERGY][1] == 0).all()
    assert not out.extras[keys.BLOCKED].any() and core.last_step_info["room_ticks"][1] == 0
    # the default core (and v0) steps every room
    v0 = BulletEscapeRoomCore(2, 1, physics="v0")
    s = v0.reset(None, None, CPU, None, torch.Size([2]))
    s, _ = v0.step_live(s, action, torch.zeros(2, 2, 2), torch.tensor([True, False]))
    assert s["position"].tolist() == [[0, 2], [0, 2]]


def test_trainer_rollouts_do_not_drive_the_rooms_of_ended_episodes():
    from pimbot_rl.modules.lio import PolicyNet
    from pimbot_rl.rng import SeedStreams
    from pimbot_rl.trainers.rollout import rollout

    core = BulletEscapeRoomCore(2, 1)
    policy = PolicyNet(core.obs_dim, core.n_actions, 2, [8], (2,), epsilon=0.0)
    with torch.no_grad():  # a policy that always plays lever / door: every episode ends at step 1
        policy.parameter_list()[-1].copy_(torch.tensor([[60.0, 0.0, 0.0], [0.0, 0.0, 60.0]]).expand(2, 2, 3))
    td = rollout(core, policy, None, (2, 3), SeedStreams([0, 1], torch.device("cpu")), epsilon=0.0)
    assert td["next", keys.TERMINATED][:, :, 0].all()
    assert td.shape[-1] == 1  # nothing ran after the episodes ended


# ----------------------------------------------------------------- rendering and video
def test_render_returns_an_rgb_frame():
    env = BulletEscapeRoomEnv(2, 1, batch_size=(2,))
    env.reset()
    frame = env.render(room=1, width=96, height=64)
    assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # not a blank image
    with pytest.raises(IndexError):
        env.render(room=2)


def test_lazy_visuals_render_the_same_frames_as_eager_ones():
    frames = []
    for eager in (True, False):
        env = BulletEscapeRoomEnv(2, 1, batch_size=(2,), eager_visuals=eager)
        td = env.reset()
        _act(env, td, [[0, 2], [1, 1]])  # room 0's door opens before the first render
        frames.append(np.stack([env.render(room=r, width=64, height=48) for r in (0, 1)]))
    np.testing.assert_array_equal(frames[0], frames[1])
    assert np.abs(frames[0][0].astype(int) - frames[0][1].astype(int)).sum() > 0  # open vs closed door


def test_top_down_pixels_of_a_robot_are_where_the_frame_shows_it():
    env = BulletEscapeRoomEnv(2, 1, batch_size=(2,), layout="triangle")
    env.reset()
    world = env.core.world
    frame = env.render(room=1, width=160, height=120, top_down=True)
    poses = world.local_poses()[1]
    for u, v in world.pixels(1, poses[:, :2], 160, 120, top_down=True, z=0.11).round().astype(int):
        r, g, b = frame[v, u].astype(int)
        assert b > r + 60 and b > g + 30  # the robot's blue body (URDF colour 0.15 0.35 0.85)
    # the zones' centres: lever red, door green
    (lu, lv), (du, dv) = world.pixels(1, env.core.layout.zone_centre[[0, 2]], 160, 120, top_down=True)
    assert frame[int(lv), int(lu)].argmax() == 0 and frame[int(dv), int(du)].argmax() == 1


def test_record_episode_writes_a_gif(tmp_path):
    import imageio.v3 as iio

    env = BulletEscapeRoomEnv(2, 1)
    path = record_episode(env, [[0, 0], [0, 2]], tmp_path / "ep.gif", width=64, height=48)
    frames = iio.imread(path)
    assert path == tmp_path / "ep.gif" and frames.shape[1:] == (48, 64, 3)
    assert frames.shape[0] > 5  # frames while driving, not only one per step

    def policy(td):
        td.set(keys.ACTION, torch.tensor([0, 2]))
        return td

    path = record_episode(env, policy, tmp_path / "sub" / "policy.gif", width=32, height=24)
    assert path.is_file()
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        record_episode(env, [[0, 2]], tmp_path / "ep.avi")
    if not has_ffmpeg():
        with pytest.warns(UserWarning, match="GIF instead"):
            path = record_episode(env, [[0, 2]], tmp_path / "ep.mp4", width=32, height=24)
        assert path.suffix == ".gif" and path.is_file()


# ------------------------------------------------------------------------ bad inputs
@pytest.mark.parametrize(
    "action, match",
    [
        ([0, 3], "values in"),
        ([0, -1], "values in"),
        ([[0], [1]], "shape"),
        ([0.0, 1.0], "integer"),
    ],
)
def test_bad_actions_raise(action, match):
    env = BulletEscapeRoomEnv(2, 1)
    td = env.reset()
    td.get(keys.AGENTS).set("action", torch.tensor(action))
    with pytest.raises(ValueError, match=match):
        env.step(td)


def test_bad_incentive_raises():
    env = BulletEscapeRoomEnv(2, 1)
    td = env.reset()
    td.set(keys.ACTION, torch.tensor([1, 1]))
    td.set(keys.INCENTIVE, torch.tensor([[0.0, float("nan")], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((1, 1), {}, "n_agents"),
        ((2, 2), {}, "min_at_lever"),
        ((2, 1), {"layout": "circle"}, "layout"),
        ((2, 1), {"time_step": 0.0}, "time_step"),
        ((2, 1), {"max_speed": float("nan")}, "max_speed"),
        ((2, 1), {"slot_spacing": 0.1}, "slot_spacing"),
        ((2, 1), {"zone_spacing": 0.3}, "zone_spacing"),
        ((2, 1), {"max_steps": 0}, "max_steps"),
    ],
)
def test_bad_configuration_raises(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        BulletEscapeRoomEnv(*args, **kwargs)


def test_core_rejects_an_action_for_another_batch():
    core = BulletEscapeRoomCore(2, 1)
    state = core.reset(None, None, CPU, None, torch.Size([2]))
    with pytest.raises(ValueError, match="shape"):
        core.step(state, torch.zeros(3, 2, dtype=torch.int64), torch.zeros(3, 2, 2))
