"""The planar robot model (``physics="planar"``, pimbot_rl/envs/bullet/planar.py).

Its motors, kinematics and contacts against closed-form answers, its mass properties against
Bullet's reading of the same URDF, and the robot room it drives (rooms independent, frames
drawn where the model has the robots). Parity with the abstract room is in
test_bullet_parity.py, which runs every preset.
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

bullet = pytest.importorskip("pimbot_rl.envs.bullet")
from pimbot_rl.envs.bullet import layout  # noqa: E402
from pimbot_rl.envs.bullet.planar import PlanarWorld, robot_spec  # noqa: E402

BulletEscapeRoomCore = bullet.BulletEscapeRoomCore
BulletEscapeRoomEnv = bullet.BulletEscapeRoomEnv
record_episode = bullet.record_episode
CPU = torch.device("cpu")
DT = 1 / 12


def _world(n_agents: int = 2, kind: str = "lanes", n_rooms: int = 1) -> PlanarWorld:
    world = PlanarWorld(
        n_agents,
        layout.RoomLayout.make(kind, n_agents, 0.6, 0.3),
        time_step=DT,
        solver_iterations=10,
        wheel_torque=0.3,
    )
    world.build(n_rooms)
    return world


def _drive(world: PlanarWorld, k: int, left: float, right: float) -> None:
    body = world.robot_ids[k]
    world.set_motors(body, world.wheels, 0, targetVelocities=[left, right], forces=[0.3, 0.3])
    world.wake(body)


# ----------------------------------------------------------------------------- presets
def test_the_planar_preset_moves_the_robots_with_the_planar_world():
    core = BulletEscapeRoomCore(2, 1, physics="planar")
    assert isinstance(core.world, PlanarWorld) and core.robot_model == "planar"
    assert core.time_step == 1 / 12 and core.stop_idle_rooms
    # every Bullet preset keeps Bullet's robots; the model can be chosen on its own
    for name in ("v0", "fast", "lite"):
        assert type(BulletEscapeRoomCore(2, 1, physics=name).world) is bullet.BulletWorld
    assert isinstance(BulletEscapeRoomCore(2, 1, robot_model="planar").world, PlanarWorld)
    assert (
        type(BulletEscapeRoomCore(2, 1, physics="planar", robot_model="bullet").world) is bullet.BulletWorld
    )
    with pytest.raises(ValueError, match="robot_model must be one of"):
        BulletEscapeRoomCore(2, 1, robot_model="kinematic")
    assert isinstance(BulletEscapeRoomEnv(2, 1, physics="planar").core.world, PlanarWorld)


def test_mass_properties_are_bullets_reading_of_the_urdf():
    core = BulletEscapeRoomCore(2, 1, physics="fast")
    core.reset(None, None, CPU, None, torch.Size([]))
    c, body = core.world.client, core.world.robot_ids[0]
    base_xy = np.array(c.getBasePositionAndOrientation(body)[0][:2])
    mass = yaw = 0.0
    for link in range(-1, c.getNumJoints(body)):
        info = c.getDynamicsInfo(body, link)
        m, diagonal = info[0], np.array(info[2])
        if link == -1:  # the base's pose is its centre of mass frame
            pos, orn = c.getBasePositionAndOrientation(body)
        else:
            pos, orn = c.getLinkState(body, link)[:2]  # the link's centre of mass frame
        rot = np.array(c.getMatrixFromQuaternion(orn)).reshape(3, 3)
        mass += m
        yaw += (rot @ np.diag(diagonal) @ rot.T)[2, 2] + m * np.sum((np.array(pos[:2]) - base_xy) ** 2)
    inertia = robot_spec()
    assert inertia.mass == pytest.approx(mass, rel=1e-9)
    assert inertia.yaw_inertia == pytest.approx(yaw, rel=1e-6)
    wheel = c.getDynamicsInfo(body, core.world.wheels[0])[2]
    assert inertia.wheel_inertia == pytest.approx(max(wheel))  # the spin axis has the largest
    assert list(inertia.wheel_joints) == core.world.wheels
    assert inertia.wheel_speed_limit == core.world.max_wheel_speed


# ------------------------------------------------------------------------ motors, kinematics
def test_a_reachable_wheel_command_is_reached_in_one_step_and_drives_the_unicycle():
    world = _world()
    (x0, y0), yaw0 = world.read_poses()[0][0], float(world.read_poses()[1][0])
    _drive(world, 0, 5.0, 5.0)  # straight ahead at 5 rad/s
    world.step_simulation()
    (s_left, s_right) = world.get_joints(world.robot_ids[0], world.wheels)
    assert s_left[1] == s_right[1] == 5.0
    a, c = robot_spec().wheel_mass_matrix()
    assert s_left[3] == pytest.approx((a + c) * 5.0 / DT)  # the impulse that reaches it
    xy, yaw = world.read_poses()
    step = layout.WHEEL_RADIUS * 5.0 * DT
    np.testing.assert_allclose(xy[0], [x0 + step * math.cos(yaw0), y0 + step * math.sin(yaw0)], atol=1e-12)
    assert yaw[0] == pytest.approx(yaw0) and xy[1].tolist() == world.read_poses()[0][1].tolist()
    # turning on the spot: w = r (omega_r - omega_l) / track, no translation
    _drive(world, 0, -4.0, 4.0)
    world.step_simulation()
    xy2, yaw2 = world.read_poses()
    np.testing.assert_allclose(xy2[0], xy[0], atol=1e-12)
    assert yaw2[0] - yaw[0] == pytest.approx(layout.WHEEL_RADIUS * 8.0 / layout.WHEEL_TRACK * DT)


def test_the_motors_impulse_is_bounded_by_the_torque_limit():
    world = _world()
    _drive(world, 0, -15.0, 15.0)  # spinning on the spot at the wheels' velocity limit
    world.step_simulation()
    assert world.get_joints(world.robot_ids[0], world.wheels)[0][1] == -15.0
    _drive(world, 0, 15.0, -15.0)  # the reversal needs more than 0.3 N m for one step
    world.step_simulation()
    (s_left, s_right) = world.get_joints(world.robot_ids[0], world.wheels)
    assert s_left[3] == pytest.approx(0.3) and s_right[3] == pytest.approx(-0.3)
    assert -15.0 < s_left[1] < 15.0 and -15.0 < s_right[1] < 15.0
    for _ in range(2):
        world.step_simulation()
    assert world.get_joints(world.robot_ids[0], world.wheels)[0][1] == pytest.approx(15.0)


def test_a_sleeping_robot_is_not_integrated_and_a_frozen_room_not_at_all():
    world = _world(n_rooms=2)
    _drive(world, 0, 5.0, 5.0)
    world.sleep(world.robot_ids[0])
    before = world.read_poses()
    world.step_simulation()
    np.testing.assert_array_equal(world.read_poses()[0], before[0])
    assert world.get_joints(world.robot_ids[0], world.wheels)[0][1] == 0.0  # sleeping wheels stop
    _drive(world, 2, 5.0, 5.0)
    world.freeze(np.array([1]))  # (the controller freezes only rooms whose robots are parked)
    world.step_simulation()
    np.testing.assert_array_equal(world.read_poses()[0], before[0])
    world.thaw(np.array([1]))
    world.wake(world.robot_ids[2])
    world.step_simulation()
    assert world.read_poses()[0][2, 0] > before[0][2, 0]  # thawed and woken, it drives on


# ---------------------------------------------------------------------------- contacts
def test_a_robot_driven_into_a_sleeping_one_pushes_it_and_wakes_it():
    world = _world(kind="triangle")  # the start slots are side by side along x
    xy, _ = world.read_poses()
    assert xy[1, 0] > xy[0, 0]
    # robot 0 turns towards robot 1, then drives into it
    _drive(world, 0, -3.0, 3.0)
    while abs(world.read_poses()[1][0]) > 0.05:  # spawn yaw pi/2: turn to yaw 0
        world.step_simulation()
    _drive(world, 0, 8.0, 8.0)
    for _ in range(40):
        world.step_simulation()
        xy, _ = world.read_poses()
        assert np.hypot(*(xy[1] - xy[0])) >= 2 * layout.ROBOT_RADIUS - 1e-9
    assert world._awake[1]  # hit, so woken, and pushed along
    assert xy[1, 0] > world.origin[0, 0] + world.layout.slot[1, 1, 0] + 0.05


def test_a_robot_driven_into_a_wall_stops_against_it():
    world = _world(n_rooms=2)
    _drive(world, 2, 10.0, 10.0)  # room 1's robot 0 faces the door wall (+x)
    for _ in range(60):
        world.step_simulation()
    local = world.read_poses()[0][2] - world.origin[1]
    assert local[0] == pytest.approx(world.layout.half_size[0] - layout.ROBOT_RADIUS, abs=1e-12)
    assert local[1] == pytest.approx(world.layout.slot[1, 0, 1])  # straight on, not deflected
    assert world.get_joints(world.robot_ids[2], world.wheels)[0][1] == 10.0  # the wheels slip


# ------------------------------------------------------------------------- the room
def test_planar_rooms_of_a_batch_are_exactly_the_rooms_alone():
    # the triangle layout, where robots collide: every number equal, bit for bit
    actions = [[[2, 0], [0, 2], [1, 0]], [[0, 2], [2, 2], [2, 0]], [[1, 1], [0, 0], [2, 2]]]
    batched = BulletEscapeRoomCore(2, 1, layout="triangle", physics="planar")
    state = batched.reset(None, None, CPU, None, torch.Size([3]))
    outs = []
    for a in actions:
        state, out = batched.step(state, torch.tensor(a), torch.zeros(3, 2, 2))
        outs.append((state["pose"].clone(), out.reward, out.extras[keys.ENERGY], out.extras[keys.COLLIDED]))
    assert any(o[3].any() for o in outs)  # some robots did collide
    for room in range(3):
        alone = BulletEscapeRoomCore(2, 1, layout="triangle", physics="planar")
        s = alone.reset(None, None, CPU, None, torch.Size([1]))
        for k, a in enumerate(actions):
            s, out = alone.step(s, torch.tensor([a[room]]), torch.zeros(1, 2, 2))
            pose, reward, energy, collided = outs[k]
            assert torch.equal(s["pose"][0], pose[room]) and torch.equal(out.reward[0], reward[room])
            assert torch.equal(out.extras[keys.ENERGY][0], energy[room])
            assert torch.equal(out.extras[keys.COLLIDED][0], collided[room])


def test_robot_rooms_of_one_batch_open_their_doors_by_their_own_m():
    """The robot room applies the abstract room's rules, per-room M included (a packed ER(4,2) + ER(4,3))."""
    actions = [[0, 0, 2, 2], [0, 0, 0, 2]]
    mixed = BulletEscapeRoomCore(4, 2, physics="planar")
    mixed.set_room_min_at_lever([2, 3, 3])
    state = mixed.reset(None, None, CPU, None, torch.Size([3]))
    opened = []
    for a in actions:
        state, out = mixed.step(state, torch.tensor([a] * 3), torch.zeros(3, 4, 4))
        opened.append(out.extras[keys.DOOR_OPEN].flatten().tolist())
        for room, m in enumerate((2, 3, 3)):
            assert bool(out.extras[keys.DOOR_OPEN][room]) == (a.count(0) >= m)
            # the robots that reached the door leave through it only where it opened
            assert (out.reward[room] == 10.0).any().item() == (a.count(0) >= m)
    assert opened == [[True, False, False], [True, True, True]]


def test_a_move_costs_the_work_of_starting_and_stopping_and_ends_at_the_slot():
    core = BulletEscapeRoomCore(2, 1, physics="planar")
    state = core.reset(None, None, CPU, None, torch.Size([1]))
    state, out = core.step(state, torch.tensor([[0, 2]]), torch.zeros(1, 2, 2))
    assert state["position"].tolist() == [[0, 2]]
    slots = core.layout.slot[[0, 2], [0, 1]]
    gap = np.hypot(*(state["pose"][0, :, :2].numpy() - slots).T)
    assert (gap < core.arrive_tolerance).all()
    # the lanes are symmetric: both robots do the same work over the same path
    energy, distance = out.extras[keys.ENERGY].flatten(), out.extras[keys.DISTANCE].flatten()
    assert energy[0] == pytest.approx(energy[1]) and distance[0] == pytest.approx(distance[1])
    # spinning the wheels up to cruise needs at least the kinetic energy of robot and wheels
    inertia = robot_spec()
    omega = core.max_speed / layout.WHEEL_RADIUS
    kinetic = inertia.mass * core.max_speed**2 / 2 + inertia.wheel_inertia * omega**2
    assert kinetic < energy[0] < 4 * kinetic
    assert 0.6 - 2 * core.arrive_tolerance < distance[0] < 0.7


def test_frames_show_the_robots_where_the_model_has_them():
    env = BulletEscapeRoomEnv(2, 1, batch_size=(2,), layout="triangle", physics="planar")
    td = env.reset()
    td = td.clone()
    td.set(keys.ACTION, torch.tensor([[2, 0], [0, 2]]))
    env.step(td)
    world = env.core.world
    for room in (0, 1):
        frame = env.render(room=room, width=160, height=120, top_down=True)
        poses = world.local_poses()[room]
        assert (np.hypot(*(poses[:, :2] - world.layout.slot[1]).T) > 0.3).all()  # they moved
        for u, v in world.pixels(room, poses[:, :2], 160, 120, top_down=True, z=0.11).round().astype(int):
            r, g, b = frame[v, u].astype(int)
            assert b > r + 60 and b > g + 30  # the robot's blue body


def test_env_options_physics_selects_the_model_from_the_command_line():
    from pimbot_rl.config.compose import compose_config
    from pimbot_rl.envs.registry import make_core

    for override, model in (([], bullet.BulletWorld), (["env.options.physics=planar"], PlanarWorld)):
        env = compose_config(["env=bullet_er_4_2", *override]).env
        core = make_core(
            env.kind, n_agents=env.n_agents, min_at_lever=env.min_at_lever, options=dict(env.options)
        )
        assert type(core.world) is model and core.layout_name == "lanes"


def test_bullets_rooms_are_made_only_to_draw_a_frame():
    core = BulletEscapeRoomCore(2, 1, layout="triangle", physics="planar")
    state = core.reset(None, None, CPU, None, torch.Size([2]))
    state, out = core.step(state, torch.tensor([[0, 2], [2, 0]]), torch.zeros(2, 2, 2))
    assert core.world.client is None  # training and evaluation never need Bullet
    frame = core.render(room=0, width=64, height=48)
    assert core.world.client is not None and frame.std() > 10
    # stepping after drawing is the model's, as before: the same as a world never drawn
    ref = BulletEscapeRoomCore(2, 1, layout="triangle", physics="planar")
    s_ref = ref.reset(None, None, CPU, None, torch.Size([2]))
    s_ref, _ = ref.step(s_ref, torch.tensor([[0, 2], [2, 0]]), torch.zeros(2, 2, 2))
    state, _ = core.step(state, torch.tensor([[1, 1], [0, 0]]), torch.zeros(2, 2, 2))
    s_ref, _ = ref.step(s_ref, torch.tensor([[1, 1], [0, 0]]), torch.zeros(2, 2, 2))
    assert torch.equal(state["pose"], s_ref["pose"])
    # a new batch size drops the drawn rooms; the next frame draws the new ones
    core.reset(None, None, CPU, None, torch.Size([3]))
    assert core.render(room=2, width=64, height=48).shape == (48, 64, 3)
    with pytest.raises(IndexError):
        core.render(room=3)
    core.close()
    with pytest.raises(RuntimeError, match="reset before rendering"):
        core.render()


def test_record_episode_films_the_planar_robots(tmp_path):
    import imageio.v3 as iio

    env = BulletEscapeRoomEnv(2, 1, layout="triangle", physics="planar")
    path = record_episode(env, [[2, 0], [1, 1]], tmp_path / "ep.gif", width=64, height=48, top_down=True)
    frames = iio.imread(path)
    assert frames.shape[0] > 5 and frames.shape[1:] == (48, 64, 3)
    assert np.abs(frames[0].astype(int) - frames[len(frames) // 2].astype(int)).sum() > 0  # they move


def test_robots_of_a_mirror_symmetric_crossing_get_past_each_other():
    # triangle start: robot 0 (left) drives to the door (top right), robot 1 to the lever (top
    # left); their paths are mirror images, and equal contact shares would stall them side by side
    core = BulletEscapeRoomCore(2, 1, layout="triangle", physics="planar")
    state = core.reset(None, None, CPU, None, torch.Size([1]))
    state, out = core.step(state, torch.tensor([[2, 0]]), torch.zeros(1, 2, 2))
    assert core.last_step_info["collided"].all()  # they did touch
    assert state["position"].tolist() == [[2, 0]] and not out.extras[keys.BLOCKED].any()
