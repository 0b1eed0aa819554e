"""``reproduce --robots``: the grid's trained policies evaluated in the robot room, next to the abstract room."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.trainers import EnvConfig, TrainConfig, Trainer

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("pybullet") is None, reason="pybullet is not installed"
)

robots = pytest.importorskip("pimbot_rl.experiments.robots")


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A tiny grid: the ER(2,1) LIO and bypass cells of 2 seeds (a few episodes each)."""
    root = tmp_path_factory.mktemp("grid")
    for cond in ("none", "bypass_policy"):
        env = EnvConfig()  # er_2_1
        cfg = TrainConfig(
            env=env,
            manipulation={"name": cond},
            n_seeds=2,
            episodes=4,
            eval_every=4,
            n_eval=2,
            progress=False,
            logger=[],
            run_dir=str(root / "runs" / f"er_2_1__{cond}"),  # algorithm lio: no suffix
        )
        Trainer(cfg).train()
    return root


def test_every_complete_cell_is_evaluated_on_robots_and_cached(grid, tmp_path):
    results, missing = robots.run_transfers(
        grid, tmp_path / "robots", layouts=("lanes",), n_eval=3, algorithm="lio"
    )
    assert sorted(r.condition for r in results) == ["bypass_policy", "none"]
    assert "er_2_1__partial_communication" in missing and "er_4_2__none" in missing
    for r in results:
        assert r.seeds == [0, 1] and r.n_eval == 3 and r.episode == 4 and r.layout == "lanes"
        # lanes: robots never touch, so every twin episode is the abstract one exactly
        assert r.counts["changed_steps"] == r.counts["collision_steps"] == r.counts["block_steps"] == 0
        assert r.robots["success_rate"] == r.abstract["success_rate"]
        assert r.robots["collective_return"] == r.abstract["collective_return"]
        assert len(r.robots["energy_0"]) == 2 and "energy_0" not in r.abstract
    bypass = next(r for r in results if r.condition == "bypass_policy")
    assert bypass.robots["energy_0"] == [0.0, 0.0]  # the adversary never moves
    # cached: a second call reuses the files (no evaluation), and says nothing
    said = []
    again, _ = robots.run_transfers(
        grid, tmp_path / "robots", layouts=("lanes",), n_eval=3, algorithm="lio", log=said.append
    )
    assert said == [] and [r.robots for r in again] == [r.robots for r in results]
    assert json.loads((tmp_path / "robots" / "er_2_1__none__lanes.json").read_text())["job"] == "er_2_1__none"


def test_the_robot_report_tabulates_embeds_the_gifs_and_the_energy_figure(grid, tmp_path):
    report = tmp_path / "report"
    lines = robots.robot_report(
        grid, report, tmp_path / "robots", layouts=("lanes",), n_eval=2, algorithm="lio", log=lambda *_: None
    )
    text = "\n".join(lines)
    assert "| ER(2,1) | LIO | lanes |" in text and "| ER(2,1) | BP | lanes |" in text
    assert (
        "2 of 2 (room, condition, layout) cells had no step whose outcome a collision or block changed"
        in text
    )
    for rel in ("figures/robots/none.gif", "figures/robots/bypass_policy.gif", "figures/robots_energy.png"):
        assert f"]({rel})" in text and (report / rel).is_file()  # relative paths that resolve
    assert (report / "figures" / "robots" / "none.gif").stat().st_size < 1_000_000
    standalone = (report / "ROBOTS.md").read_text()
    assert (
        standalone.startswith("# The grid's policies on robots")
        and "](figures/robots/none.gif)" in standalone
    )


def test_disturbances_count_the_steps_a_block_changed():
    """One ER(2,1) episode per case, one step: robot 1 blocked on its way to the door."""
    obs = torch.zeros(2, 1, 1, 2, 7)
    obs[..., 1] = 1.0  # both at the start
    action = torch.tensor([0, 2]).expand(2, 1, 1, 2)
    # case 0: as planned (lever + door); case 1: robot 1 blocked, counted at the start (stayed)
    reward = torch.tensor([[-1.0, 10.0], [-1.0, 0.0]]).reshape(2, 1, 1, 2, 1)
    terminated = torch.tensor([True, False]).reshape(2, 1, 1, 1)
    blocked = torch.tensor([[False, False], [False, True]]).reshape(2, 1, 1, 2, 1)
    td = TensorDict(
        {
            keys.OBSERVATION: obs,
            keys.ACTION: action,
            "valid": torch.ones(2, 1, 1, dtype=torch.bool),
            "next": {
                keys.REWARD: reward,
                keys.DOOR_OPEN: torch.ones(2, 1, 1, 1, dtype=torch.bool),
                keys.TERMINATED: terminated,
                keys.BLOCKED: blocked,
                keys.COLLIDED: blocked,
            },
        },
        batch_size=(2, 1, 1),
    )
    twin = TensorDict(
        {"next": {keys.TERMINATED: torch.ones(2, 1, 1, 1, dtype=torch.bool)}}, batch_size=(2, 1, 1)
    )
    counts = robots.disturbances(td, twin, min_at_lever=1)
    assert counts == {
        "steps": 2,
        "collision_steps": 1,
        "block_steps": 1,
        "changed_steps": 1,
        "collision_changed": 1,
        "changed_unblocked": 0,
        "episodes": 2,
        "success_differs": 1,
    }


def test_reproduce_robots_report_only_evaluates_an_existing_grid(grid, tmp_path):
    from pimbot_rl import cli

    report, cache = tmp_path / "report", tmp_path / "robots"
    argv = ["reproduce", "--report-only", "--robots", "--out", str(grid), "--report-dir", str(report)]
    cli.main([*argv, "--robots-dir", str(cache), "--algorithm", "lio", "--rooms", "er_2_1"])
    text = (report / "REPORT.md").read_text()
    assert "## The grid's policies on robots" in text and "| ER(2,1) | LIO | triangle |" in text
    assert "![LIO on robots](figures/robots/none.gif)" in text
    assert len(list(cache.glob("*.json"))) == 4  # 2 cells x 2 layouts
    assert not (grid / "robots").exists()  # nothing written into the grid
    assert "env.options.physics" not in text
    # another physics preset: the cached evaluations are redone with it, and the report says so
    cli.main(
        [
            *argv,
            "--robots-dir",
            str(cache),
            "--algorithm",
            "lio",
            "--rooms",
            "er_2_1",
            "--robots-physics",
            "planar",
        ]
    )
    text = (report / "REPORT.md").read_text()
    assert "env.options.layout=LAYOUT env.options.physics=planar` gives the same numbers" in text
    cached = [json.loads(p.read_text()) for p in cache.glob("*.json")]
    assert len(cached) == 4 and all(c["physics"] == {"physics": "planar"} for c in cached)


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--robots", "--robots-physics", "slow"], "--robots-physics must be one of"),
        (["--robots-physics", "planar"], "--robots-physics needs --robots"),
    ],
)
def test_reproduce_rejects_a_bad_robots_physics_before_any_work(tmp_path, capsys, extra, match):
    from pimbot_rl import cli

    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--report-only", "--out", str(tmp_path / "grid"), *extra])
    assert match in capsys.readouterr().err
    assert not (tmp_path / "grid").exists()


def test_train_init_from_fine_tunes_a_grid_policy_on_robots(grid, tmp_path):
    from pimbot_rl import cli

    run_dir = tmp_path / "ft"
    source = grid / "runs" / "er_2_1__none"
    overrides = [
        "env=bullet_er_2_1",
        "env.options.layout=triangle",
        "n_seeds=2",
        "episodes=2",
        "eval_every=2",
    ]
    cli.main(["train", *overrides, "n_eval=2", "progress=false", f"run_dir={run_dir}", f"init_from={source}"])
    assert "energy_0" in (run_dir / "eval.csv").read_text().splitlines()[0]
