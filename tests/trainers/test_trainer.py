"""The trainer: ε schedule, metrics on hand-made episodes, seeds, checkpoints and learning."""

from __future__ import annotations

import math

import pandas as pd
import pytest
import torch
from _common import escape_room_episode, ipd_episode, small_config

from pimbot_rl.trainers import (
    AlgorithmConfig,
    ConfigError,
    EnvConfig,
    TrainConfig,
    Trainer,
    episode_metrics,
    epsilon_at,
)
from pimbot_rl.trainers.io import CheckpointError, load_checkpoint
from pimbot_rl.trainers.rng import SeedStreams, sample_categorical
from pimbot_rl.trainers.trainer import RunDirExistsError


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): 60 episodes, evaluated and checkpointed every 20."""
    return dict(episodes=60, eval_every=20, n_eval=4, checkpoint_every=20)


def test_epsilon_schedule_is_linear_then_constant():
    assert epsilon_at(0, 0.5, 0.1, 1000) == 0.5
    assert epsilon_at(500, 0.5, 0.1, 1000) == pytest.approx(0.3)
    assert epsilon_at(1000, 0.5, 0.1, 1000) == pytest.approx(0.1)
    assert epsilon_at(10**6, 0.5, 0.1, 1000) == pytest.approx(0.1)
    assert epsilon_at(2500, 1.0, 0.01, 5000) == pytest.approx(0.505)


def test_escape_room_metrics_on_a_hand_made_episode():
    td = escape_room_episode()  # the door opens at step 1; step 2 lies after the end
    m = episode_metrics(td, "escape_room")
    assert m["return_0"].item() == 9.0 and m["return_1"].item() == -1.0  # step 2 is after termination
    assert m["collective_return"].item() == 8.0
    assert m["success_rate"].item() == 1.0 and m["steps"].item() == 2.0
    assert m["given_0"].item() == pytest.approx(2.0) and m["received_1"].item() == pytest.approx(2.0)
    assert m["given_1"].item() == pytest.approx(0.2) and m["received_0"].item() == pytest.approx(0.2)
    assert m["total_return_0"].item() == pytest.approx(9.0 + 0.2 - 2.0)
    assert m["door_0"].item() == 2.0 and m["lever_1"].item() == 1.0 and m["lever_0"].item() == 0.0


def test_ipd_metrics_are_per_round():
    td = ipd_episode()
    m = episode_metrics(td, "ipd")
    assert m["return_0"].item() == pytest.approx(-7.0 / 4) and m["return_1"].item() == pytest.approx(-1.0)
    assert m["coop_0"].item() == pytest.approx(0.75) and m["coop_1"].item() == pytest.approx(0.5)
    assert m["success_rate"].item() == pytest.approx(0.5)  # mutual cooperation in 2 of 4 rounds
    assert m["given_0"].item() == pytest.approx(1.0) and m["received_1"].item() == pytest.approx(1.0)


def test_seed_streams_are_independent_of_the_batch():
    a, b = SeedStreams([7, 8, 9]), SeedStreams([8])
    for _ in range(100):  # crosses the internal block boundary
        ua, ub = a.uniform((5, 2)), b.uniform((5, 2))
        torch.testing.assert_close(ua[1], ub[0])
    probs = torch.tensor([[0.2, 0.3, 0.5]]).expand(20000, 3)
    counts = torch.bincount(sample_categorical(probs, SeedStreams([0]).uniform((20000,))[0]), minlength=3)
    assert torch.allclose(counts / 20000.0, probs[0], atol=0.02)


def test_seed_runs_the_same_alone_or_in_a_batch(tmp_path, make_cfg):
    together = Trainer(make_cfg("together", seeds=[3, 4, 5])).train()
    alone = Trainer(make_cfg("alone", seeds=[4])).train()
    df_t = pd.read_csv(tmp_path / "together" / "eval.csv")
    df_a = pd.read_csv(tmp_path / "alone" / "eval.csv")
    row_t = df_t[df_t.seed == 4].reset_index(drop=True)
    pd.testing.assert_frame_equal(row_t, df_a, check_exact=False, rtol=1e-5)
    assert together["episode"] == alone["episode"] == 60


def test_eval_csv_has_the_contract_columns(tmp_path, make_cfg):
    Trainer(make_cfg("er", env=EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2))).train()
    df = pd.read_csv(tmp_path / "er" / "eval.csv")
    for col in ["episode", "seed", "collective_return", "success_rate", "steps"]:
        assert col in df.columns
    for i in range(3):
        for col in ["return", "total_return", "given", "received", "lever", "door"]:
            assert f"{col}_{i}" in df.columns
    assert sorted(df.episode.unique()) == [20, 40, 60] and sorted(df.seed.unique()) == [0, 1]
    Trainer(make_cfg("ipd", env=EnvConfig(name="ipd", kind="ipd"), eval_every=30)).train()
    df = pd.read_csv(tmp_path / "ipd" / "eval.csv")
    assert {"coop_0", "coop_1"} <= set(df.columns)
    assert (tmp_path / "ipd" / "config.yaml").exists()


def test_resume_continues_bit_identically(tmp_path, make_cfg):
    full = Trainer(make_cfg("full", episodes=80)).train()
    part = make_cfg("part", episodes=40)
    Trainer(part).train()
    resumed = make_cfg("part", episodes=80, resume=True)
    Trainer(resumed).train()
    a = (tmp_path / "full" / "eval.csv").read_text()
    b = (tmp_path / "part" / "eval.csv").read_text()
    assert a == b
    ca, cb = (
        load_checkpoint(tmp_path / "full" / "checkpoint.pt"),
        load_checkpoint(tmp_path / "part" / "checkpoint.pt"),
    )
    for x, y in zip(ca["policy"] + ca["incentive"], cb["policy"] + cb["incentive"]):
        assert torch.equal(x, y)
    assert full["episode"] == 80


def test_checkpoint_round_trip_and_safety(tmp_path, make_cfg):
    tr = Trainer(make_cfg("ck", episodes=20))
    tr.train()
    state = load_checkpoint(tmp_path / "ck" / "checkpoint.pt")
    other = Trainer(make_cfg("ck2", episodes=20))
    other.load_state_dict(state)
    for a, b in zip(tr.policy.parameter_list(), other.policy.parameter_list()):
        assert torch.equal(a, b)
    assert other.episode == 20 and other.streams.counter == tr.streams.counter
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt"):
        load_checkpoint(bad)
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes((tmp_path / "ck" / "checkpoint.pt").read_bytes()[:200])
    with pytest.raises(CheckpointError, match="trunc.pt"):
        load_checkpoint(truncated)
    mismatch = Trainer(make_cfg("ck3", episodes=20, algorithm=AlgorithmConfig(lr_actor=0.5)))
    with pytest.raises(CheckpointError, match="different configuration"):
        mismatch.load_state_dict(state)


def test_existing_run_dir_is_never_overwritten_silently(tmp_path, make_cfg):
    Trainer(make_cfg("x", episodes=20)).train()
    before = (tmp_path / "x" / "eval.csv").read_text()
    with pytest.raises(RunDirExistsError, match="resume=true"):
        Trainer(make_cfg("x", episodes=20)).train()
    assert (tmp_path / "x" / "eval.csv").read_text() == before
    Trainer(make_cfg("x", episodes=20, overwrite=True)).train()


@pytest.mark.parametrize(
    "field,kw",
    [
        ("env.min_at_lever", dict(env=EnvConfig(n_agents=2, min_at_lever=2))),
        ("algorithm.lr_actor", dict(algorithm=AlgorithmConfig(lr_actor=-1.0))),
        ("n_seeds", dict(n_seeds=0)),
        ("adversary", dict(adversary=2)),
        ("algorithm.name", dict(algorithm=AlgorithmConfig(name="ppo"))),
        ("episodes", dict(episodes=0)),
        ("algorithm.gamma", dict(algorithm=AlgorithmConfig(gamma=math.nan))),
    ],
)
def test_invalid_config_names_the_field(make_cfg, field, kw):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        make_cfg(**kw).validate()


def test_unknown_config_field_is_an_error():
    with pytest.raises(ConfigError, match="algorithm.lr_actr"):
        TrainConfig.from_dict({"algorithm": {"lr_actr": 1.0}})


@pytest.mark.slow
def test_lio_learns_escape_room_and_beats_pg(tmp_path):
    """End-to-end: collective return of LIO on ER(2,1) rises by a clear margin; PG's does not."""
    results = {}
    for name in ("lio", "pg"):
        cfg = small_config(
            tmp_path / name,
            algorithm=AlgorithmConfig(name=name, lr_actor=1e-3, epsilon_div=300),
            n_seeds=4,
            episodes=2500,
            eval_every=100,
            n_eval=20,
        )
        Trainer(cfg).train()
        g = pd.read_csv(tmp_path / name / "eval.csv").groupby("episode").collective_return.mean()
        results[name] = (g.iloc[:3].mean(), g.iloc[-5:].mean())
    start, end = results["lio"]
    assert end > start + 3.0 and end > 6.0, results
    assert end > results["pg"][1] + 3.0, results


def test_rollout_incentives_are_computed_on_the_executed_action(make_cfg):
    """Regression: under bypass the incentives sent must follow the executed (not intended) joint action."""
    from pimbot_rl.trainers.rollout import rollout

    tr = Trainer(make_cfg("bp", n_seeds=3, manipulation={"name": "bypass_policy"}))
    td = rollout(
        tr.core, tr.policy, tr.incentive, (3, 4), tr.streams, epsilon=0.5, act_transforms=tr.act_transforms
    )
    action = td["agents", "action"]
    assert bool((action[..., 0] == 1).all())  # the adversary always stays
    assert bool((td["agents", "intended_action"][..., 0] != 1).any())  # ... although it intended to move
    with torch.no_grad():
        expected = tr.incentive(td["agents", "observation"], action)
    valid = td["valid"]
    torch.testing.assert_close(td["agents", "incentive"][valid], expected[valid])


def test_video_policy_computes_incentives_on_the_executed_action(make_cfg):
    """Regression (issue 12): ``seed_policy`` (evaluation videos) computed the incentives before the
    bypass, on the intended joint action; it now runs the trainer's own act step."""
    from pimbot_rl.envs import EscapeRoomEnv
    from pimbot_rl.trainers.callbacks import seed_policy

    tr = Trainer(make_cfg("video", n_seeds=2, manipulation={"name": "bypass_policy"}))
    seed = 1
    policy = seed_policy(tr, seed, generator=torch.Generator().manual_seed(0))
    env = EscapeRoomEnv(2, 1)
    inc_params = [p.detach()[seed : seed + 1] for p in tr.incentive.parameter_list()]
    moved = False
    for _ in range(20):
        td = policy(env.reset())
        obs, action = td["agents", "observation"], td["agents", "action"]
        assert action[0] == 1  # the adversary stays
        with torch.no_grad():
            expected = tr.incentive.functional(inc_params, obs.unsqueeze(0), action.unsqueeze(0))[0]
        torch.testing.assert_close(td["agents", "incentive"], expected)
        moved |= bool(action[1] != 1)
    assert moved
