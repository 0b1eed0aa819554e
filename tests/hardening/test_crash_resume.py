"""Crash safety: a run killed at any moment loses at most the work since its last checkpoint,
and ``resume=true`` continues bit-identically (eval.csv text and every learned tensor).

* in-process: signals between iterations, ``KeyboardInterrupt`` in the middle of one, a crash
  (an exception no handler catches, like a kill), torn CSV rows, failing writes, stale temp
  files, a second trainer on a live run directory;
* real processes: ``pimbot-rl train`` processes killed with SIGKILL / SIGTERM / SIGINT at seeded
  random moments (``_kill_harness.py`` forks one process per attempt after importing once), and
  a few ``python -m pimbot_rl.cli train`` subprocesses.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _common import small_config
from _hardening_common import assert_same_run

from pimbot_rl.cli import compose_config
from pimbot_rl.trainers import AlgorithmConfig, Callback, Trainer
from pimbot_rl.trainers import io as rio
from pimbot_rl.trainers.trainer import RunDirExistsError, TrainingInterrupted

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): 40 episodes, evaluated every 5, checkpointed every 10."""
    return dict(episodes=40, n_eval=3, checkpoint_every=10)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, run_fields) -> Path:
    """An uninterrupted 40-episode run (LIO, ER(2,1), 2 seeds)."""
    d = tmp_path_factory.mktemp("ref") / "run"
    Trainer(small_config(d, **run_fields)).train()
    return d


class _At(Callback):
    """Call ``action(trainer)`` once, at the end of the iteration reaching ``episode``."""

    def __init__(self, episode: int, action) -> None:
        self.episode, self.action, self.fired = episode, action, False

    def on_iteration_end(self, trainer, losses):
        if trainer.episode == self.episode and not self.fired:
            self.fired = True
            self.action(trainer)


class _Crash(BaseException):
    """Stands for a kill: no handler of the trainer catches it (nothing is saved on the way out)."""


def _crash(trainer) -> None:
    raise _Crash


def _status(run_dir: Path) -> dict:
    return json.loads((run_dir / "status.json").read_text())


def _ckpt_episode(run_dir: Path) -> int:
    return int(rio.load_checkpoint(run_dir / "checkpoint.pt")["episode"])


# --------------------------------------------------------------------------- in-process
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_cleanly_with_a_checkpoint_and_resumes_bit_identically(
    tmp_path, make_cfg, reference, sig
):
    d = tmp_path / "run"
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    tr = Trainer(make_cfg(d), callbacks=[_At(23, lambda t: signal.raise_signal(sig))])
    with pytest.raises(TrainingInterrupted) as info:
        tr.train()
    assert info.value.signum == sig and info.value.checkpoint_saved
    assert isinstance(info.value, KeyboardInterrupt)  # the documented contract still holds
    st = _status(d)
    assert st["status"] == "interrupted" and st["episode"] == 23 and st["signal"] == sig.name
    assert _ckpt_episode(d) == 23  # the final checkpoint is at the stop, not at the last period
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers  # restored
    Trainer(make_cfg(d, resume=True)).train()
    assert _status(d)["status"] == "complete"
    assert_same_run(reference, d)


def test_keyboard_interrupt_mid_iteration_never_saves_the_torn_state(tmp_path, make_cfg, reference):
    """Bug (fixed): a KeyboardInterrupt raised inside an iteration (here after the incentive
    step, before θ ← θ̂) was followed by a checkpoint of that half-updated state, so the resumed
    run silently diverged from the uninterrupted one."""
    d = tmp_path / "run"
    tr = Trainer(make_cfg(d))
    apply_update = tr.loss.apply_update
    calls = {"n": 0}

    def interrupted_update(la):
        calls["n"] += 1
        if calls["n"] == 23:
            raise KeyboardInterrupt
        apply_update(la)

    tr.loss.apply_update = interrupted_update
    with pytest.raises(TrainingInterrupted) as info:
        tr.train()
    assert not info.value.checkpoint_saved
    assert _status(d)["status"] == "interrupted"
    assert _ckpt_episode(d) == 20  # the last periodic checkpoint is kept
    Trainer(make_cfg(d, resume=True)).train()
    assert_same_run(reference, d)


def test_crash_with_torn_and_extra_rows_recomputes_them_bit_identically(tmp_path, make_cfg, reference):
    d = tmp_path / "run"

    with pytest.raises(_Crash):
        Trainer(make_cfg(d), callbacks=[_At(28, _crash)]).train()
    assert _status(d)["status"] == "running"  # as a killed process leaves it
    assert _ckpt_episode(d) == 20
    text = (d / "eval.csv").read_text()
    assert "\n25," in text  # rows past the checkpoint exist ...
    with open(d / "eval.csv", "a") as f:
        f.write("30,0,1.5,0.2")  # ... and a torn one, as a kill in the middle of a write leaves it
    (d / ".checkpoint.pt.abc123.tmp").write_bytes(b"half a checkpoint")
    Trainer(make_cfg(d, resume=True)).train()
    assert not list(d.glob(".*.tmp"))  # the killed writer's temp file is cleaned up
    assert_same_run(reference, d)


def test_resume_of_a_complete_run_changes_nothing(tmp_path, make_cfg, reference):
    d = tmp_path / "run"
    Trainer(make_cfg(d)).train()
    before = (d / "eval.csv").read_text()
    Trainer(make_cfg(d, resume=True)).train()
    assert (d / "eval.csv").read_text() == before
    assert_same_run(reference, d)


def test_resume_without_checkpoint_never_discards_another_configurations_rows(tmp_path, make_cfg):
    d = tmp_path / "run"
    with pytest.raises(_Crash):
        Trainer(make_cfg(d), callbacks=[_At(7, _crash)]).train()
    assert not (d / "checkpoint.pt").exists() and (d / "eval.csv").read_text().count("\n") == 3
    before = (d / "eval.csv").read_text()
    other = make_cfg(d, resume=True, algorithm=AlgorithmConfig(lr_actor=0.5))
    with pytest.raises(RunDirExistsError, match="different configuration"):
        Trainer(other).train()
    assert (d / "eval.csv").read_text() == before
    # the same configuration restarts from scratch (the rows are recomputed identically)
    Trainer(make_cfg(d, resume=True)).train()
    assert (d / "eval.csv").read_text().startswith(before)


def test_a_second_trainer_cannot_touch_a_live_run(tmp_path, make_cfg):
    d = tmp_path / "run"
    Trainer(make_cfg(d, episodes=10)).train()
    before = {p.name: p.read_bytes() for p in d.iterdir() if p.is_file() and p.name != ".lock"}
    with rio.RunLock(d):  # another live process holds the run
        for kw in (dict(resume=True, episodes=20), dict(overwrite=True)):
            with pytest.raises(RunDirExistsError, match="in use by another training process"):
                Trainer(make_cfg(d, **kw)).train()
    after = {p.name: p.read_bytes() for p in d.iterdir() if p.is_file() and p.name != ".lock"}
    assert after == before
    Trainer(make_cfg(d, resume=True, episodes=20)).train()  # the lock died with its holder


def test_eval_csv_append_never_leaves_a_torn_row(tmp_path, monkeypatch):
    """Bug (fixed): ``os.write`` was called once; a short write lost the rest of the rows and a
    failing one (disk full) left half a row that the next append glued to its own."""
    path = tmp_path / "eval.csv"
    csv = rio.EvalCSV(path, ["episode", "seed", "x"])
    rows = [{"episode": 5, "seed": s, "x": 0.1 * s} for s in range(3)]
    csv.append(rows)
    good = path.read_bytes()
    real_write = os.write

    def half_then_full(fd, data):  # the kernel may write less than asked
        data = bytes(data)
        return real_write(fd, data[: max(1, len(data) // 2)])

    monkeypatch.setattr(rio.os, "write", half_then_full)
    csv.append(rows)
    assert path.read_bytes() == good + good[len("episode,seed,x\n") :]
    before = path.read_bytes()

    def disk_full(fd, data):
        real_write(fd, bytes(data)[:7])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rio.os, "write", disk_full)
    with pytest.raises(OSError):
        csv.append(rows)
    assert path.read_bytes() == before  # cut back: no torn row


def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    rio.atomic_write_bytes(path, b"old")
    for target in ("replace", "fsync"):

        def boom(*a, **k):
            raise OSError(errno.EIO, "I/O error")

        with monkeypatch.context() as m:
            m.setattr(rio.os, target, boom)
            with pytest.raises(OSError):
                rio.atomic_write_bytes(path, b"new")
        assert path.read_bytes() == b"old"
        assert not list(tmp_path.glob(".*.tmp"))


def test_status_tracks_the_run(tmp_path, make_cfg):
    d = tmp_path / "run"
    seen = []
    Trainer(make_cfg(d, episodes=10), callbacks=[_At(5, lambda t: seen.append(_status(d)))]).train()
    assert seen[0]["status"] == "running" and seen[0]["pid"] == os.getpid()
    st = _status(d)
    assert st["status"] == "complete" and st["episode"] == 10 and st["last_checkpoint_episode"] == 10


# ---------------------------------------------------------------------- real processes
HARNESS_OVERRIDES = ["n_seeds=2", "n_eval=3", "logger=[csv]"]


def _run_harness(tmp_path: Path, scenarios: list[dict]) -> list[dict]:
    spec = {"root": str(tmp_path), "scenarios": scenarios}
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", WANDB_MODE="offline")
    proc = subprocess.run(
        [sys.executable, str(HERE / "_kill_harness.py"), json.dumps(spec)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _summary(results: list[dict]) -> str:
    lines = []
    for r in results:
        during = sum(a["during_write"] for a in r["attempts"])
        lines.append(
            f"{r['name']}: {len(r['attempts'])} kill points, {during} inside a checkpoint write, "
            f"rc={[a['rc'] for a in r['attempts']]}, identical={r['csv_identical'] and r['params_identical']}"
        )
    return "\n".join(lines)


@pytest.mark.slow
def test_killed_at_random_moments_resumes_bit_identically(tmp_path):
    """Real processes killed at seeded random moments, all compared with one clean run:

    * SIGKILL between sparse checkpoints (rows past the checkpoint dropped and recomputed);
    * SIGKILL with a checkpoint every episode, aimed at the moment a checkpoint temp file
      exists (inside the atomic write);
    * SIGTERM and SIGINT: exit 143 / 130, status "interrupted", a final checkpoint.
    """
    scenario = {
        "name": "er21",
        "overrides": [*HARNESS_OVERRIDES, "episodes=80", "eval_every=5"],
        "chains": [
            {
                "name": "sigkill",
                "extra": ["checkpoint_every=7"],
                "kills": 4,
                "delay": [0.02, 0.5],
                "seed": 11,
            },
            {
                "name": "sigkill_in_write",
                "extra": ["checkpoint_every=1"],
                "kills": 3,
                "delay": [0.0, 0.2],
                "seed": 12,
                "during_checkpoint_write": True,
            },
            {
                "name": "sigterm",
                "extra": ["checkpoint_every=25"],
                "kills": 2,
                "delay": [0.02, 0.25],
                "seed": 13,
                "signal": "SIGTERM",
            },
            {
                "name": "sigint",
                "extra": ["checkpoint_every=25"],
                "kills": 2,
                "delay": [0.02, 0.25],
                "seed": 14,
                "signal": "SIGINT",
            },
        ],
    }
    results = _run_harness(tmp_path, [scenario])
    print(_summary(results))
    codes = {"sigkill": -signal.SIGKILL, "sigkill_in_write": -signal.SIGKILL, "sigterm": 143, "sigint": 130}
    for r in results:
        assert r["final_rc"] == 0, r
        assert r["same_config"], "a config preset changed while the test ran; rerun it"
        assert r["csv_identical"] and r["params_identical"], r
        assert r["optimiser_identical"] and r["streams_identical"], r
        assert not r["leftover_temps"], r
        assert any(a["rc"] != 0 for a in r["attempts"]), r  # at least one attempt was stopped
        for a in r["attempts"]:
            if a["rc"] == 0:
                continue  # finished before the signal
            assert a["rc"] == codes[r["name"]], (r["name"], a)
            assert not a["torn_csv"] or r["name"].startswith("sigkill"), a
            if r["name"] in ("sigterm", "sigint"):
                assert a["status"] == "interrupted" and a["checkpoint_episode"] is not None, a


def _cli_proc(overrides: list[str]) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="offline")
    return subprocess.Popen(
        [sys.executable, "-m", "pimbot_rl.cli", "train", *overrides],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=REPO,
    )


def _wait_running(proc: subprocess.Popen, run_dir: Path, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.stderr.read()
        try:
            st = json.loads((run_dir / "status.json").read_text())
            if st.get("pid") == proc.pid and st.get("status") == "running":
                return
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        time.sleep(0.01)
    raise TimeoutError


def _wait_rows(run_dir: Path, rows: int, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            if (run_dir / "eval.csv").read_text().count("\n") - 1 >= rows:
                return
        except FileNotFoundError:
            pass
        time.sleep(0.002)
    raise TimeoutError


@pytest.mark.slow
def test_real_cli_subprocess_sigkill_then_resume(tmp_path):
    """``python -m pimbot_rl.cli train`` killed with SIGKILL mid-run, then ``resume=true`` to
    the end == one uninterrupted run (eval.csv text and parameters)."""
    d = tmp_path / "run"
    overrides = ["n_seeds=2", "episodes=120", "eval_every=5", "n_eval=3", "checkpoint_every=9"]
    overrides += ["progress=false", f"run_dir={d}"]
    reference = tmp_path / "ref"
    Trainer(compose_config([*overrides[:-1], f"run_dir={reference}"])).train()

    proc = _cli_proc(overrides)
    _wait_running(proc, d)
    _wait_rows(d, 2 * 9)  # (2 seeds) killed after evaluation 9 of 24, between checkpoints
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode in (-signal.SIGKILL, 0)
    from pimbot_rl import cli

    cli.main(["train", *overrides, "resume=true"])
    assert _status(d)["status"] == "complete"
    assert_same_run(reference, d)
