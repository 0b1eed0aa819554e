"""Crash safety of the packed launcher: a pack's checkpoints are one unit, and a re-launch is the uninterrupted sweep.

* real launches (``_packed_kill.py``): SIGKILL at deterministic points of the pack's file
  writes (between two jobs' pending checkpoints, between two renames, between two jobs'
  ``eval.csv`` rows) and at seeded random moments of the whole launcher; every re-launch plans
  with two workers where the first had one; every job ends byte-identical to the
  uninterrupted sweep;
* the Hydra launcher (``pimbot-rl train -m ... hydra/launcher=packed``), killed between two
  jobs' checkpoint writes and re-launched with the default workers (the issue's reproduction);
* in-process: :func:`settle_pending_checkpoints` finishes or undoes every interrupted state,
  jobs resumed apart by hand train as one pack per episode, the recorded plan is replayed.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import _packed_kill as pk
import pytest
from _common import small_config

from pimbot_rl.experiments.packing import PlanError, read_plan, replay_plan
from pimbot_rl.trainers import Trainer
from pimbot_rl.trainers import io as rio
from pimbot_rl.trainers.packed import PackedTrainer, train_packed
from pimbot_rl.trainers.run_dir import PENDING_CHECKPOINT, settle_pending_checkpoints

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sweep_reference(tmp_path_factory):
    """The uninterrupted packed sweep and its wall time."""
    root = tmp_path_factory.mktemp("packed_ref") / "ref"
    wall = pk.reference(root)
    return root, wall


@pytest.mark.slow
def test_a_pack_killed_inside_its_file_writes_and_at_random_finishes_as_the_uninterrupted_sweep(
    tmp_path, sweep_reference
):
    """Killed between two jobs' pending checkpoints, between two renames, between two jobs'
    evaluation rows, then at a random moment of the whole launcher (every job staged, before
    the renames: ``test_settling_brings_every_job_of_a_pack_to_one_episode``)."""
    ref, wall = sweep_reference
    res = pk.run_chain(tmp_path / "chain", pk.SUITE_CHAIN, pk.random_delays(7, wall, kills=1))
    assert res["kills"] >= len(pk.SUITE_CHAIN), res  # every fault point was reached
    assert res["complete"], res
    assert pk.compare(ref, tmp_path / "chain") == []
    plan = read_plan(tmp_path / "chain" / "packs" / "plan.json")
    assert [len(jobs) for _, jobs in plan] == [3]  # one pack, as first planned (two workers would split it)


def _train_m(sweep: Path, *extra: str, fault: str | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, WANDB_MODE="offline", PYTHONPATH=str(REPO))
    env.pop("PIMBOT_RL_FAULT", None)
    if fault:
        env["PIMBOT_RL_FAULT"] = fault
    # the jobs of _packed_kill.py (the multirun decides resume; the packed launcher sets threads)
    jobs = [o for o in pk.OVERRIDES if o.split("=")[0] not in ("resume", "threads")]
    cmd = [sys.executable, "-m", "pimbot_rl.cli", "train", "-m", f"manipulation={','.join(pk.JOBS)}", *jobs]
    cmd += ["hydra/launcher=packed", f"hydra.sweep.dir={sweep}", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=sweep.parent, timeout=600)


@pytest.mark.slow
def test_the_issue_reproduction_a_killed_packed_multirun_is_finished_by_its_relaunch(
    tmp_path, sweep_reference
):
    """Bug (fixed): the jobs' checkpoints were written one after another, so a SIGKILL between
    two writes left them at two episodes, and every re-launch packed them together again and
    died in ``_restore_jobs``; a re-launch with other workers also planned other packs."""
    ref, _ = sweep_reference  # the same jobs, trained uninterrupted (run_packs, one worker)
    killed = _train_m(tmp_path / "d", "hydra.launcher.n_workers=1", fault="pack_staged:4")
    assert killed.returncode == 1, killed.stderr[-3000:]  # a failed job: exit 1, as other launchers
    err = [ln for ln in (killed.stdout + killed.stderr).splitlines() if ln.startswith("pimbot-rl: error:")]
    assert len(err) == 3 and all("killed by SIGKILL" in ln for ln in err), killed.stderr[-3000:]
    again = _train_m(tmp_path / "d")  # two workers: re-planned, the pack would be split
    assert again.returncode == 0, again.stderr[-3000:]
    assert "1 pack(s) as recorded in packs/plan.json" in again.stderr + again.stdout
    for m in pk.JOBS:
        (job,) = (tmp_path / "d").glob(f"*manipulation={m},*")
        assert (ref / m / "eval.csv").read_bytes() == (job / "eval.csv").read_bytes(), m
        assert (job / ".hydra" / "overrides.yaml").is_file()  # written once the job was accepted


# ------------------------------------------------------------------------------ in-process
@pytest.fixture
def pack_cfgs(tmp_path):
    """Three jobs of one pack: 30 episodes, checkpoints every 10."""
    return [
        small_config(
            tmp_path / m, episodes=30, eval_every=5, checkpoint_every=10, manipulation={"name": m}, logger=[]
        )
        for m in ("none", "fake_incentive", "reverse_policy")
    ]


def _episode(path: Path) -> int:
    return int(rio.load_checkpoint(path)["episode"])


def _stage_next(cfgs, monkeypatch, fault_at: str) -> None:
    """Train the pack to 10 episodes, then to 20 with a crash at ``fault_at`` of the second checkpoint."""
    from pimbot_rl.trainers import faults

    PackedTrainer([dataclasses.replace(c, episodes=10) for c in cfgs]).train()

    class Crash(BaseException):
        pass

    def crash(name):
        if name == fault_at[0]:
            crash.n += 1
            if crash.n == fault_at[1]:
                raise Crash

    crash.n = 0
    monkeypatch.setattr(faults, "point", crash)
    with pytest.raises(Crash):
        PackedTrainer([dataclasses.replace(c, episodes=20, resume=True) for c in cfgs]).train()
    monkeypatch.undo()


@pytest.mark.parametrize(
    "fault_at,settled_at",
    [
        (("pack_staged", 1), 10),  # one job staged: undone
        (("pack_staged", 2), 10),  # two of three: undone
        (("pack_staged", 3), 20),  # all staged, none renamed: finished
        (("pack_committed", 1), 20),  # one renamed: finished
        (("pack_committed", 2), 20),
    ],
)
def test_settling_brings_every_job_of_a_pack_to_one_episode(
    tmp_path, pack_cfgs, monkeypatch, fault_at, settled_at
):
    _stage_next(pack_cfgs, monkeypatch, fault_at)
    dirs = [Path(c.run_dir) for c in pack_cfgs]
    before = {_episode(d / "checkpoint.pt") for d in dirs}
    assert any((d / PENDING_CHECKPOINT).exists() for d in dirs)
    assert len(before) == 2 or fault_at[0] == "pack_staged"  # renames half done: two episodes
    assert settle_pending_checkpoints(dirs)
    assert {_episode(d / "checkpoint.pt") for d in dirs} == {settled_at}
    assert not any((d / PENDING_CHECKPOINT).exists() for d in dirs)
    assert settle_pending_checkpoints(dirs) is None  # nothing left to settle
    # the pack resumes and ends as the uninterrupted one
    results = PackedTrainer([dataclasses.replace(c, resume=True) for c in pack_cfgs]).train()
    assert [r["episode"] for r in results] == [30, 30, 30]


def test_the_uninterrupted_pack_is_what_a_settled_pack_resumes_to(tmp_path, pack_cfgs, monkeypatch):
    ref = [dataclasses.replace(c, run_dir=str(tmp_path / "ref" / Path(c.run_dir).name)) for c in pack_cfgs]
    PackedTrainer(ref).train()
    _stage_next(pack_cfgs, monkeypatch, ("pack_committed", 1))
    PackedTrainer([dataclasses.replace(c, resume=True) for c in pack_cfgs]).train()
    for a, b in zip(ref, pack_cfgs):
        assert (Path(a.run_dir) / "eval.csv").read_bytes() == (Path(b.run_dir) / "eval.csv").read_bytes()


def test_a_damaged_pending_checkpoint_is_undone(tmp_path, pack_cfgs, monkeypatch):
    _stage_next(pack_cfgs, monkeypatch, ("pack_committed", 1))
    dirs = [Path(c.run_dir) for c in pack_cfgs]
    pending = [d / PENDING_CHECKPOINT for d in dirs if (d / PENDING_CHECKPOINT).exists()]
    pending[0].write_bytes(b"garbage")  # a job whose pending file was damaged lacks episode 20
    assert "undid" in settle_pending_checkpoints(dirs)
    assert sorted(_episode(d / "checkpoint.pt") for d in dirs) == [10, 10, 20]  # each a state of its own run


def test_a_run_resumed_alone_undoes_its_pending_checkpoint(tmp_path, pack_cfgs, monkeypatch):
    _stage_next(pack_cfgs, monkeypatch, ("pack_staged", 1))
    first = Path(pack_cfgs[0].run_dir)
    assert (first / PENDING_CHECKPOINT).exists()
    Trainer(dataclasses.replace(pack_cfgs[0], resume=True)).train()
    assert not (first / PENDING_CHECKPOINT).exists() and _episode(first / "checkpoint.pt") == 30


def test_jobs_resumed_apart_by_hand_train_as_one_pack_per_episode(tmp_path, pack_cfgs):
    """Bug (fixed): ``_restore_jobs`` raised, and the pack could never be trained again."""
    PackedTrainer([dataclasses.replace(c, episodes=10) for c in pack_cfgs]).train()
    Trainer(dataclasses.replace(pack_cfgs[0], episodes=20, resume=True)).train()  # one job on alone
    results = train_packed([dataclasses.replace(c, resume=True) for c in pack_cfgs])
    assert {r["status"] for r in results.values()} == {"complete"}
    assert {_episode(Path(c.run_dir) / "checkpoint.pt") for c in pack_cfgs} == {30}


def test_a_job_whose_eval_csv_lost_rows_fails_alone_and_its_pack_trains_on(tmp_path, pack_cfgs):
    PackedTrainer([dataclasses.replace(c, episodes=10) for c in pack_cfgs]).train()
    bad = Path(pack_cfgs[1].run_dir) / "eval.csv"
    bad.write_bytes(bad.read_bytes()[:-40])  # rows the checkpoint recorded are gone
    damaged = bad.read_bytes()
    results = train_packed([dataclasses.replace(c, resume=True) for c in pack_cfgs])
    assert results[str(bad.parent)]["status"] == "failed"
    assert "shorter than the checkpoint (episode 10) recorded" in results[str(bad.parent)]["error"]
    assert bad.read_bytes() == damaged  # nothing of the refused job was touched
    assert [results[c.run_dir]["status"] for c in (pack_cfgs[0], pack_cfgs[2])] == ["complete", "complete"]


# ------------------------------------------------------------------------------ the plan
def _cfgs(root: Path, names, **kw):
    return [small_config(root / n, manipulation={"name": n}, **kw) for n in names]


def test_the_recorded_plan_is_replayed_whatever_the_workers(tmp_path):
    log_dir = tmp_path / "packs"
    cfgs = _cfgs(tmp_path, ("none", "fake_incentive", "reverse_policy"))
    recorded = [(0, ["../reverse_policy", "../none", "../fake_incentive"])]
    packs, record = replay_plan(cfgs, recorded, log_dir, workers=8)
    assert [[Path(c.run_dir).name for c in p.cfgs] for p in packs] == [
        ["reverse_policy", "none", "fake_incentive"]
    ]
    assert record == recorded and packs[0].id == 0
    # a new job is planned among the new ones and recorded after them
    more = cfgs + _cfgs(tmp_path, ("partial_communication",))
    packs, record = replay_plan(more, recorded, log_dir, workers=8)
    assert sorted(len(p.cfgs) for p in packs) == [1, 3] and record[-1] == (1, ["../partial_communication"])
    # a job whose own run failed leaves its recorded pack
    rio.write_status(tmp_path / "none", status="failed", reason="non-finite")
    packs, _ = replay_plan(cfgs, recorded, log_dir, workers=1)
    assert sorted(len(p.cfgs) for p in packs) == [1, 2]


@pytest.mark.parametrize(
    "text", ["{", "[]", '{"format": 2, "packs": []}', '{"format": 1, "packs": [{"id": "x"}]}', "\x00\xff"]
)
def test_a_damaged_plan_is_an_error_naming_it(tmp_path, text):
    path = tmp_path / "plan.json"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(PlanError, match="plan.json"):
        read_plan(path)


def test_a_damaged_plan_fails_the_packed_multirun_in_one_line(tmp_path):
    (tmp_path / "d" / "packs").mkdir(parents=True)
    (tmp_path / "d" / "packs" / "plan.json").write_text("{")
    out = _train_m(tmp_path / "d", "episodes=10", "checkpoint_every=10")
    assert out.returncode == 1
    errors = [ln for ln in (out.stdout + out.stderr).splitlines() if ln.startswith("pimbot-rl: error:")]
    assert errors and all("plan.json is damaged" in ln for ln in errors), out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    assert (tmp_path / "d" / "packs" / "plan.json").read_text() == "{"  # left for the user to look at
