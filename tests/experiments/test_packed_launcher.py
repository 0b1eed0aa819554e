"""hydra/launcher=packed and reproduce's packed default: one process per pack, one run dir per job.

The multiruns are real ``pimbot-rl train -m`` subprocesses. A packed job's ``eval.csv`` is the
job trained alone (the trainer-level guarantee is tested in tests/trainers/test_packed.py);
here: the launcher composes, packs, skips and fails jobs as Hydra's other launchers do.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd

from pimbot_rl.config.compose import compose_config
from pimbot_rl.experiments.aggregate import collect, find_run_dirs
from pimbot_rl.experiments.packing import plan_packs
from pimbot_rl.trainers import Trainer

TINY = ["episodes=60", "n_seeds=2", "eval_every=30", "n_eval=2", "progress=false"]
CONDITIONS = "manipulation=none,partial_communication,fake_incentive"


def _train_m(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, WANDB_MODE="offline", PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    cmd = [
        sys.executable,
        "-m",
        "pimbot_rl.cli",
        "train",
        "-m",
        *args,
        "hydra/launcher=packed",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    ]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)


def test_a_packed_multirun_gives_each_job_its_run_alone(tmp_path):
    # one worker: the three jobs stay one pack (with more cores it is halved so that none idles)
    out = _train_m(tmp_path, CONDITIONS, *TINY, "hydra.launcher.n_workers=1")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "3 job(s) in 1 pack(s)" in out.stderr + out.stdout
    runs = find_run_dirs(tmp_path / "sweep")
    assert len(runs) == 3
    table, _ = collect(tmp_path / "sweep")
    assert set(table["manipulation.name"]) == {"none", "partial_communication", "fake_incentive"}
    for run in runs:
        status = json.loads((run / "status.json").read_text())
        assert status["status"] == "complete" and status["pack_jobs"] == 3
        assert (run / ".hydra" / "overrides.yaml").is_file()
        name = next(p for p in run.name.split(",") if p.startswith("manipulation="))
        alone = compose_config([name, *TINY, f"run_dir={tmp_path / 'alone' / name.split('=')[1]}"])
        Trainer(alone).train()
        pd.testing.assert_frame_equal(
            pd.read_csv(run / "eval.csv"), pd.read_csv(Path(alone.run_dir) / "eval.csv"), rtol=1e-5, atol=1e-6
        )
    # a re-launch skips the complete runs
    again = _train_m(tmp_path, CONDITIONS, *TINY, "hydra.launcher.n_workers=1")
    assert again.returncode == 0 and (again.stderr + again.stdout).count("skipped:") == 3


def test_a_learning_rate_sweep_trains_as_one_pack(tmp_path):
    """Issue 14's sweep: jobs that differ in their learning rates share one pack (per-row rates)."""
    sweep = ["algorithm.lr_incentive=1e-4,3e-3", "algorithm.lr_actor=1e-4,1e-3"]
    out = _train_m(tmp_path, *sweep, *TINY, "hydra.launcher.n_workers=1")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "4 job(s) in 1 pack(s)" in out.stderr + out.stdout
    runs = find_run_dirs(tmp_path / "sweep")
    assert len(runs) == 4
    for run in runs:
        status = json.loads((run / "status.json").read_text())
        assert status["status"] == "complete" and status["pack_jobs"] == 4
        overrides = [p for p in run.name.split(",") if p.startswith("algorithm.lr_")]
        assert len(overrides) == 2
        name = "_".join(overrides).replace("=", "-")
        alone = compose_config([*overrides, *TINY, f"run_dir={tmp_path / 'alone' / name}"])
        Trainer(alone).train()
        pd.testing.assert_frame_equal(
            pd.read_csv(run / "eval.csv"), pd.read_csv(Path(alone.run_dir) / "eval.csv"), rtol=1e-5, atol=1e-5
        )


def test_a_job_with_a_bad_config_fails_alone(tmp_path):
    out = _train_m(tmp_path, "manipulation=fake_incentive", "adversary=0,5", *TINY)
    # agent 5 does not exist in ER(2,1): that job fails with the reason, the other trains
    assert out.returncode != 0
    assert "adversary: must be an agent index in [0, 2)" in out.stderr + out.stdout
    ok = [r for r in find_run_dirs(tmp_path / "sweep") if (r / "eval.csv").exists()]
    assert len(ok) == 1


def test_plan_packs_keeps_rooms_and_resume_episodes_apart(tmp_path):
    def cfg(*ov):
        return compose_config([*TINY, f"run_dir={tmp_path / '_'.join(ov).replace('=', '-')}", *ov])

    cfgs = [cfg("manipulation=none"), cfg("manipulation=fake_incentive"), cfg("env=ipd"), cfg("env=er_4_2")]
    # numeric hyperparameters pack (one value per row); the update rule and gamma do not
    rates = [cfg("algorithm.lr_actor=1e-3", "algorithm.lr_incentive=3e-3"), cfg("algorithm.r_max=3.0")]
    assert [len(p.cfgs) for p in plan_packs([cfgs[0], *rates])] == [3]
    other = [cfg("algorithm=lio_reference"), cfg("algorithm.gamma=0.9")]
    assert sorted(len(p.cfgs) for p in plan_packs([cfgs[0], *other])) == [1, 1, 1]
    packs = plan_packs(cfgs)
    assert sorted(len(p.cfgs) for p in packs) == [1, 1, 2]
    assert [p.cost for p in packs] == sorted((p.cost for p in packs), reverse=True)  # longest first
    assert {c.env.name for c in packs[0].cfgs} == {"er_2_1"}  # two jobs cost more than one
    small = plan_packs(cfgs[:2], max_rows=2)  # 4 rows, at most 2 per pack
    assert [len(p.cfgs) for p in small] == [1, 1]
    # two cores, one pack of two jobs: halved so that both cores train
    assert [len(p.cfgs) for p in plan_packs(cfgs[:2], workers=2)] == [1, 1]
    assert [len(p.cfgs) for p in plan_packs(cfgs[:2], workers=1)] == [2]


def test_plan_packs_splits_a_pack_only_where_that_shortens_the_plan(tmp_path):
    from pimbot_rl.experiments.packing import makespan

    def cfg(i, *ov):
        # the grid's length (nothing trains here): a pack's start-up cost is small beside it
        return compose_config([*TINY, "n_seeds=10", "episodes=25000", f"run_dir={tmp_path / str(i)}", *ov])

    # the paper grid's shape: one room with many jobs, two 4-agent rooms with few, one small job
    er21 = [cfg(i, f"seed={10 * i}") for i in range(18)]
    er4 = [cfg(100 + i, f"env={env}", f"seed={10 * i}") for i in range(4) for env in ("er_4_2", "er_4_3")]
    pg = [cfg(200, "algorithm=pg")]
    cfgs = [*er21, *er4, *pg]
    one = plan_packs(cfgs, workers=1)
    # one core: nothing to gain from a split; ER(4,2) and ER(4,3) are one pack (one M per row)
    assert sorted(len(p.cfgs) for p in one) == [1, 8, 18]
    # two cores: the two big packs already keep both busy, so neither is split
    two = plan_packs(cfgs, workers=2)
    assert sorted(len(p.cfgs) for p in two) == [1, 8, 18]
    assert all(len({c.env.n_agents for c in p.cfgs}) == 1 for p in two)  # N never mixes
    # without the 4-agent rooms, the one big pack would leave a core idle: it is split
    lone = plan_packs([*er21, *pg], workers=2)
    assert makespan(lone, 2) < makespan(plan_packs([*er21, *pg], workers=1), 2)
    assert sorted(c.run_dir for p in lone for c in p.cfgs) == sorted(c.run_dir for c in [*er21, *pg])
    # costliest first, and no pack was split that a core could not use
    assert [p.cost for p in lone] == sorted((p.cost for p in lone), reverse=True)
    assert len(lone) <= 2 + 3
    # many cores: every room is spread over them
    many = plan_packs(cfgs, workers=16)
    assert makespan(many, 16) < makespan(two, 2) and max(len(p.cfgs) for p in many) < 18
    # short jobs: a split would pay a process's start-up for little, so nothing is split
    short = [dataclasses.replace(c, episodes=20) for c in cfgs]
    assert sorted(len(p.cfgs) for p in plan_packs(short, workers=2)) == [1, 8, 18]
