"""Sweeps (issue 7): Hydra multirun with joblib and submitit_local, one run directory per job,
re-launching skips complete runs, killed jobs are reported, the missing-plugin error.

The multiruns are real: ``pimbot-rl train -m`` subprocesses whose jobs run in joblib's worker
processes or in submitit's job processes, on tiny configs (40 episodes, 1 seed).
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pimbot_rl.cli import compose_config, main
from pimbot_rl.config import CONFIG_DIR
from pimbot_rl.experiments import launch
from pimbot_rl.experiments import task as job_task
from pimbot_rl.experiments.aggregate import collect, find_run_dirs
from pimbot_rl.utils import pid_alive

TINY = ["episodes=40", "n_seeds=1", "eval_every=20", "n_eval=2", "progress=false"]
SWEEP = ["algorithm.lr_actor=0.001,0.01", "seed=0,1"]
COMBOS = {(0.001, 0), (0.001, 1), (0.01, 0), (0.01, 1)}

needs_joblib = pytest.mark.skipif(
    not launch.launcher_available("joblib"), reason="hydra-joblib-launcher not installed (pimbot-rl[sweeps])"
)
needs_submitit = pytest.mark.skipif(
    not launch.launcher_available("submitit_local"),
    reason="hydra-submitit-launcher not installed (pimbot-rl[sweeps])",
)


def _env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", WANDB_MODE="offline")


def train(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pimbot_rl.cli", "train", *args],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def aggregate(capsys, *args: str) -> tuple[int, str]:
    """``pimbot-rl aggregate`` in this process (the same entry point as the console script)."""
    code = 0
    try:
        main(["aggregate", *map(str, args)])
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr()
    return code, out.out + out.err


def check_complete_sweep(sweep_dir: Path) -> None:
    table, runs = collect(sweep_dir)
    assert [r.status for r in runs] == ["complete"] * 4, [(r.path, r.status, r.detail) for r in runs]
    # one directory per job, inside the sweep dir; Hydra's .hydra/ (and .submitit/) are not runs
    assert len({r.path for r in runs}) == 4
    assert all(r.path.parent == sweep_dir and (r.path / ".hydra").is_dir() for r in runs)
    assert find_run_dirs(sweep_dir) == sorted(r.path for r in runs)
    assert {"algorithm.lr_actor", "seed", "env.name", "run_dir", "success_rate"} <= set(table.columns)
    assert set(zip(table["algorithm.lr_actor"], table["seed"])) == COMBOS
    for r in runs:
        # the run records its resolved config, seeds, git commit and package versions
        assert r.config["run_dir"] == str(r.path)
        meta = json.loads((r.path / "meta.json").read_text())
        assert meta["seeds"] == [r.config["seed"]]
        assert "git_commit" in meta and meta["versions"]["torch"] and meta["versions"]["hydra-core"]
        assert len(r.eval) == 2  # evaluations at episodes 20 and 40


# ----------------------------------------------------------------------------- joblib
@pytest.fixture(scope="module")
def joblib_sweep(tmp_path_factory):
    if not launch.launcher_available("joblib"):
        pytest.skip("hydra-joblib-launcher not installed (pimbot-rl[sweeps])")
    cwd = tmp_path_factory.mktemp("joblib")
    sweep_dir = cwd / "sweep"
    args = [
        "-m",
        *TINY,
        *SWEEP,
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep_dir}",
    ]
    proc = train(*args, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return cwd, sweep_dir, args


@needs_joblib
def test_joblib_multirun_gives_one_complete_aggregatable_run_per_job(joblib_sweep, capsys):
    cwd, sweep_dir, _ = joblib_sweep
    check_complete_sweep(sweep_dir)
    assert not (cwd / "runs").exists()  # the single-run default run_dir was not used
    code, out = aggregate(capsys, sweep_dir, "--group-by", "algorithm.lr_actor")
    assert code == 0, out
    assert "4 runs found, 4 complete" in out
    assert "| 0.001 | 2 | 2 |" in out and "| 0.01 | 2 | 2 |" in out  # 2 runs x 1 seed per group
    table = (sweep_dir / "aggregate.csv").read_text().splitlines()
    assert len(table) == 1 + 4 * 2 and "algorithm.lr_actor" in table[0]
    assert "Sweep summary" in (sweep_dir / "report" / "REPORT.md").read_text()


@needs_joblib
def test_relaunching_the_same_multirun_skips_the_complete_runs(joblib_sweep):
    cwd, sweep_dir, args = joblib_sweep
    before = {p: p.read_bytes() for p in sweep_dir.glob("*/eval.csv")}
    assert len(before) == 4
    proc = train(*args, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (proc.stdout + proc.stderr).count("already holds a complete run") == 4
    assert {p: p.read_bytes() for p in sweep_dir.glob("*/eval.csv")} == before


# ----------------------------------------------------------------------------- submitit
@needs_submitit
def test_submitit_local_multirun_gives_complete_aggregatable_runs(tmp_path, capsys):
    sweep_dir = tmp_path / "sweep"
    proc = train(
        "-m", *TINY, *SWEEP, "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep_dir}", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (sweep_dir / ".submitit").is_dir()
    check_complete_sweep(sweep_dir)
    code, out = aggregate(capsys, sweep_dir)
    assert code == 0, out
    assert "by algorithm.lr_actor" in out  # the swept field is found without --group-by
    assert (sweep_dir / "aggregate.csv").is_file()


# ----------------------------------------------------------------------------- reproduce
@needs_joblib
def test_reproduce_dispatches_the_grid_through_a_launcher(tmp_path):
    out = tmp_path / "grid"
    cmd = [sys.executable, "-m", "pimbot_rl.cli", "reproduce", "--launcher", "joblib", "--workers", "1"]
    cmd += ["--out", str(out), "--report-dir", str(tmp_path / "report"), "--rooms", "er_2_1"]
    cmd += ["--conditions", "none", "--no-defences", "--no-baseline", "--episodes", "40", "--seeds", "1"]
    cmd += ["--algorithm", "lio"]  # the run layout of the per-giver learner (no learner suffix)
    proc = subprocess.run(cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[1/1] er_2_1__none: ok" in proc.stdout
    run_dir = out / "runs" / "er_2_1__none"  # the layout of --launcher local
    assert (run_dir / ".hydra").is_dir() and (out / "runs" / "multirun.yaml").is_file()
    _, runs = collect(out)
    assert [(r.path, r.status) for r in runs] == [(run_dir, "complete")]
    assert "launcher: joblib" in (tmp_path / "report" / "REPORT.md").read_text()
    proc = subprocess.run(cmd, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0 and "[1/1] er_2_1__none: reused" in proc.stdout, proc.stderr[-3000:]


# ----------------------------------------------------------------------------- killed
def _wait_running(run_dirs, proc, timeout: float = 90) -> tuple[Path, dict]:
    """Poll until one of ``run_dirs`` (a path or a glob pattern under a directory) reports running."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for status_file in run_dirs():
            try:
                status = json.loads(status_file.read_text())
            except (FileNotFoundError, json.JSONDecodeError):
                continue
            if status.get("status") == "running" and status.get("episode", 0) > 0:
                return status_file.parent, status
        assert proc.poll() is None, "the training exited early"
        time.sleep(0.2)
    pytest.fail("the run never reported running")


def test_a_killed_train_process_is_reported_as_killed(tmp_path, capsys):
    run_dir = tmp_path / "sweep" / "long"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pimbot_rl.cli", "train", *TINY, "episodes=1000000", f"run_dir={run_dir}"],
        cwd=tmp_path,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _, status = _wait_running(lambda: [run_dir / "status.json"], proc)
        assert status["pid"] == proc.pid
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert json.loads((run_dir / "status.json").read_text())["status"] == "running"  # what a kill leaves
    (tmp_path / "sweep" / "never_started" / ".hydra").mkdir(parents=True)  # a job that failed early
    code, out = aggregate(capsys, tmp_path / "sweep")
    assert code == 1, out
    assert f"KILLED: {run_dir} process {proc.pid} is gone" in out
    assert "UNFINISHED:" in out and "never_started Hydra job without a run" in out
    _, runs = collect(tmp_path / "sweep")
    assert sorted(r.status for r in runs) == ["killed", "unfinished"]


@needs_submitit
def test_a_killed_submitit_local_job_is_reported_as_killed(tmp_path, capsys):
    sweep_dir = tmp_path / "sweep"
    parent = subprocess.Popen(
        [
            *(sys.executable, "-m", "pimbot_rl.cli", "train", "-m", *TINY, "episodes=1000000", "seed=3"),
            *("hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep_dir}"),
        ],
        cwd=tmp_path,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the launcher, submitit's controllers and jobs: one process group
    )
    try:
        run_dir, status = _wait_running(lambda: sorted(sweep_dir.glob("*/status.json")), parent)
        job_pid = status["pid"]
        assert job_pid != parent.pid  # the job's own process (started by submitit) trains
        os.kill(job_pid, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while pid_alive(job_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        code, out = aggregate(capsys, sweep_dir)
    finally:
        os.killpg(parent.pid, signal.SIGKILL)
        parent.wait()
    assert code == 1, out
    assert f"KILLED: {run_dir} process {job_pid} is gone" in out


# ----------------------------------------------------------------------------- fast units
def test_compose_config_keeps_the_single_run_default_and_explicit_run_dir():
    assert compose_config(["seed=3"]).run_dir == "runs/er_2_1/lio-none-none/seed3x1"
    assert compose_config(["run_dir=/tmp/x"]).run_dir == "/tmp/x"


def _as_multirun_job(overrides: list[str], output_dir: str):
    """Compose like a multirun job and install its Hydra runtime (as the launchers do)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("config", overrides=["hydra.mode=MULTIRUN", *overrides], return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.runtime.output_dir = output_dir
    HydraConfig.instance().set_config(cfg)
    task = copy.deepcopy(cfg)
    with open_dict(task):
        del task["hydra"]
    return task


def test_in_a_multirun_the_default_run_dir_is_the_job_output_dir():
    from hydra.core.hydra_config import HydraConfig

    try:
        task = _as_multirun_job(["algorithm.lr_actor=0.01"], "/sweep/job7")
        assert job_task.in_multirun()
        assert job_task.job_container(task)["run_dir"] == "/sweep/job7"
        task = _as_multirun_job(["run_dir=/elsewhere"], "/sweep/job8")
        assert job_task.job_container(task)["run_dir"] == "/elsewhere"  # explicit run_dir wins
    finally:
        HydraConfig.instance().cfg = None
    assert not job_task.in_multirun()
    assert compose_config().run_dir == "runs/er_2_1/lio-none-none/seed0x1"  # no stale runtime


def test_prepare_job_skips_resumes_or_refuses(tmp_path):
    from pimbot_rl.config.schema import AlgorithmConfig
    from pimbot_rl.trainers import TrainConfig, Trainer
    from pimbot_rl.trainers.io import write_status

    def cfg(**kw):
        base = dict(episodes=20, eval_every=10, n_eval=2, progress=False, run_dir=str(tmp_path / "r"))
        return TrainConfig(**{**base, **kw}).validate()

    assert job_task.prepare_job(cfg()) == "new"
    Trainer(cfg()).train()
    assert job_task.prepare_job(cfg()) == "skip"
    assert job_task.prepare_job(cfg(progress=True, threads=2)) == "skip"  # run-only fields
    more = cfg(episodes=40)
    assert job_task.prepare_job(more) == "resume" and more.resume
    with pytest.raises(job_task.SweepJobError, match="different configuration.*algorithm.lr_actor"):
        job_task.prepare_job(cfg(algorithm=AlgorithmConfig(lr_actor=0.5)))
    assert job_task.prepare_job(cfg(algorithm=AlgorithmConfig(lr_actor=0.5), overwrite=True)) == "overwrite"
    # a run left "running" by a dead process resumes; by a live one it is refused
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        write_status(tmp_path / "r", status="running", episode=10, episodes=20, pid=sleeper.pid)
        with pytest.raises(job_task.SweepJobError, match=f"still being trained by process {sleeper.pid}"):
            job_task.prepare_job(cfg())
    finally:
        sleeper.kill()
        sleeper.wait()
    again = cfg()
    assert job_task.prepare_job(again) == "resume" and again.resume


def test_find_run_dirs_ignores_hidden_folders(tmp_path):
    (tmp_path / "a" / ".hydra").mkdir(parents=True)
    (tmp_path / "a" / ".hydra" / "config.yaml").write_text("x: 1\n")
    (tmp_path / "a" / "status.json").write_text("{}")
    (tmp_path / ".submitit" / "1").mkdir(parents=True)
    (tmp_path / ".submitit" / "1" / "config.yaml").write_text("x: 1\n")
    assert find_run_dirs(tmp_path) == [tmp_path / "a"]
    # a root inside a hidden folder still works
    hidden_root = tmp_path / ".cache" / "sweep"
    (hidden_root / "b").mkdir(parents=True)
    (hidden_root / "b" / "eval.csv").write_text("episode,seed\n")
    assert find_run_dirs(hidden_root) == [hidden_root / "b"]


def test_a_missing_launcher_plugin_is_a_one_line_error(monkeypatch, capsys):
    assert launch.launcher_choice(["-m", "seed=0,1", "hydra/launcher=joblib"]) == "joblib"
    assert launch.launcher_choice(["seed=1"]) is None
    monkeypatch.setattr(launch, "launcher_available", lambda name: False)
    for argv in (
        ["train", "-m", "seed=0,1", "hydra/launcher=joblib"],
        ["train", "-m", "hydra/launcher=slurm"],
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "pip install 'pimbot-rl[sweeps]'" in err and "\n" not in err.strip(), err
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--launcher", "submitit_slurm", "--out", "/nonexistent/x"])
    assert exc.value.code == 2
    assert "hydra-submitit-launcher" in capsys.readouterr().err


def test_reproduce_rejects_bad_hydra_overrides(capsys):
    for argv, msg in (
        (["--hydra-override", "hydra.launcher.partition=gpu"], "needs --launcher"),
        (["--launcher", "joblib", "--hydra-override", "episodes=3"], "Hydra settings"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(["reproduce", *argv])
        assert exc.value.code == 2
        assert msg in capsys.readouterr().err


def test_slurm_preset_composes_with_our_defaults():
    from hydra import compose, initialize_config_dir

    if not launch.launcher_available("slurm"):
        pytest.skip("hydra-submitit-launcher not installed (pimbot-rl[sweeps])")
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(
            "config",
            overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu"],
            return_hydra_config=True,
        )
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.partition, launcher.cpus_per_task, launcher.tasks_per_node) == ("gpu", 2, 1)
    assert launcher.timeout_min == 120 and launcher.mem_gb == 4 and launcher.array_parallelism == 64


def test_submitit_timeout_signal_becomes_a_graceful_stop(monkeypatch):
    got = []
    old_term = signal.signal(signal.SIGTERM, lambda s, f: got.append(s))
    old_usr2 = signal.getsignal(signal.SIGUSR2)
    try:
        monkeypatch.setenv("SUBMITIT_EXECUTOR", "slurm")
        job_task.stop_gracefully_on_submitit_signal()
        os.kill(os.getpid(), signal.SIGUSR2)
        for _ in range(100):
            if got:
                break
            time.sleep(0.01)
        assert got == [signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGUSR2, old_usr2)


def test_grid_jobs_become_multirun_jobs_in_the_grid_layout(tmp_path):
    from pimbot_rl.experiments.grid import hydra_job_overrides, paper_grid

    job = paper_grid(["er_2_1"], ["none"], episodes=40, n_seeds=1, defence_room=None, baseline_room=None)[0]
    ov = hydra_job_overrides(job, tmp_path)
    assert ov[: len(job.overrides)] == job.overrides
    assert f"run_dir={tmp_path / 'runs' / job.name}" in ov and f"hydra.sweep.subdir={job.name}" in ov
