"""Kill a packed sweep at chosen points and at random moments, re-launch it, compare with the uninterrupted sweep.

The sweep is three ER(2,1) jobs (no manipulation, partial communication, fake incentive) that
the packed launcher trains as one pack (:func:`pimbot_rl.experiments.packing.run_packs`,
one process per pack). A *chain* launches the sweep again and again until it completes:

* a launch with a fault (``PIMBOT_RL_FAULT=NAME:N``, :mod:`pimbot_rl.trainers.faults`) kills
  the pack's process with SIGKILL at the ``N``-th pass through the point ``NAME``: between two
  jobs' pending checkpoints, between two renames, between two jobs' ``eval.csv`` rows;
* a launch with a delay kills the launcher's whole process group (the launcher and its pack)
  with SIGKILL that many seconds after it started, wherever it is;
* once a launch recorded its plan (``packs/plan.json``), the re-launches plan with two workers
  where it had one, so only the recorded plan keeps the jobs in one pack.

Every job's ``eval.csv`` (bytes) and final checkpoint (every tensor, the streams) must equal the
uninterrupted sweep's. Run as a script (``python _packed_kill.py [N_RANDOM_CHAINS]``), it runs
the deterministic chains and that many seeded random chains and prints the counts: kills
injected, chains that ended byte-identical.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]

JOBS = ("none", "partial_communication", "fake_incentive")
OVERRIDES = [
    "env=er_2_1",
    "n_seeds=2",
    "episodes=60",
    "eval_every=10",
    "n_eval=2",
    "checkpoint_every=20",
    "progress=false",
    "logger=[csv]",
    "threads=1",
    "resume=true",
]

#: the chain the test suite runs: each launch killed at another point, then a kill at a seeded
#: random moment (seconds; scaled by the reference's wall time), then to the end
SUITE_CHAIN = ["pack_staged:4", "pack_committed:2", "eval_appended:5"]

#: the deterministic chains: the fault of each launch (None: run to the end)
FAULT_CHAINS = {
    # killed after the first job's pending checkpoint at episode 40, then after the second rename
    # of the relaunch's first checkpoint
    "between_checkpoint_writes": ["pack_staged:4", "pack_committed:2", None],
    # killed between two jobs' rows of one evaluation, then right after a whole pack checkpoint
    "between_eval_rows": ["eval_appended:5", "checkpoint_saved:1", None],
    # killed before every rename of a checkpoint (all staged), then between the first two
    "all_staged": ["pack_staged:3", "pack_staged:5", None],
}


def configs(root: Path) -> list:
    from pimbot_rl.config.compose import compose_config

    return [compose_config([f"manipulation={m}", *OVERRIDES, f"run_dir={root / m}"]) for m in JOBS]


def launch(root: Path, workers: int, fault: str | None = None, kill_after: float | None = None) -> int:
    """One launch of the sweep in ``root`` in its own process group; returns its exit code (< 0: killed)."""
    env = dict(os.environ, WANDB_MODE="offline", PYTHONPATH=str(REPO))
    env.pop("PIMBOT_RL_FAULT", None)
    if fault:
        env["PIMBOT_RL_FAULT"] = fault
    cmd = [sys.executable, str(Path(__file__).resolve()), "launch", str(root), str(workers)]
    proc = subprocess.Popen(
        cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    if kill_after is not None:
        try:
            proc.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=600)
    if proc.returncode not in (0, 1, -signal.SIGKILL):
        raise RuntimeError(f"the launch exited {proc.returncode}: {err.decode()[-3000:]}")
    return proc.returncode


def _launch_main(root: Path, workers: int) -> int:
    from pimbot_rl.experiments.packing import run_packs

    done = run_packs(configs(root), root / "packs", workers=workers, echo=lambda s: None)
    return 0 if all(r["status"] == "complete" for r in done.values()) else 1


def complete(root: Path) -> bool:
    from pimbot_rl.runfiles import read_status

    return all((read_status(root / m) or {}).get("status") == "complete" for m in JOBS)


def run_chain(root: Path, faults: list[str | None] | None = None, delays: list[float] | None = None) -> dict:
    """Launch until complete: one launch per fault (or delay), then plain launches (at most 3)."""
    steps = [("fault", f) for f in (faults or [])] + [("delay", d) for d in (delays or [])]
    codes, kills = [], 0
    for kind, value in steps:
        # once the plan is recorded, re-launch with two workers: a re-plan would split the pack in
        # two (a launch killed before it recorded its plan trained nothing, and plans afresh)
        workers = 2 if (root / "packs" / "plan.json").exists() else 1
        if kind == "fault":
            rc = launch(root, workers, fault=value)
        else:
            rc = launch(root, workers, kill_after=value)
        codes.append(rc)
        kills += value is not None and rc != 0
    finals = 0
    while not complete(root) and finals < 3:
        codes.append(launch(root, 2 if (root / "packs" / "plan.json").exists() else 1))
        finals += 1
    return {"codes": codes, "kills": kills, "complete": complete(root)}


def compare(ref: Path, other: Path) -> list[str]:
    """What differs between two sweeps (empty: every job byte-identical)."""
    import torch
    from _kill_harness import _same

    from pimbot_rl.trainers.io import load_checkpoint

    diffs = []
    for m in JOBS:
        if (ref / m / "eval.csv").read_bytes() != (other / m / "eval.csv").read_bytes():
            diffs.append(f"{m}: eval.csv")
        a, b = load_checkpoint(ref / m / "checkpoint.pt"), load_checkpoint(other / m / "checkpoint.pt")
        tensors = [*a["policy"], *a["incentive"]], [*b["policy"], *b["incentive"]]
        if len(tensors[0]) != len(tensors[1]) or not all(torch.equal(x, y) for x, y in zip(*tensors)):
            diffs.append(f"{m}: weights")
        if not _same(a["opt_incentive"], b["opt_incentive"]) or not _same(a["opt_cost"], b["opt_cost"]):
            diffs.append(f"{m}: optimisers")
        if (
            a["streams"] != b["streams"]
            or a["eval_streams"] != b["eval_streams"]
            or a["episode"] != b["episode"]
        ):
            diffs.append(f"{m}: streams or episode")
        if list((other / m).glob("checkpoint.pending.pt")) or list((other / m).glob(".*.tmp")):
            diffs.append(f"{m}: leftover files")
    return diffs


def reference(root: Path) -> float:
    """The uninterrupted sweep (one launch, one worker); returns its wall time in seconds."""
    t0 = time.monotonic()
    assert launch(root, 1) == 0
    return time.monotonic() - t0


def random_delays(seed: int, wall: float, kills: int = 3) -> list[float]:
    """Seeded kill moments between 5 % and 95 % of a launch's wall time (start-up included)."""
    rng = random.Random(seed)
    return [rng.uniform(0.05, 0.95) * wall for _ in range(kills)]


def main(argv: list[str]) -> None:
    import tempfile

    n_random = int(argv[0]) if argv else 5
    root = Path(tempfile.mkdtemp(prefix="packed_kill_"))
    wall = reference(root / "ref")
    injected = identical = chains = 0
    plans = [(name, faults, None) for name, faults in FAULT_CHAINS.items()]
    plans += [(f"random_{s}", None, random_delays(s, wall)) for s in range(n_random)]
    for name, faults, delays in plans:
        res = run_chain(root / name, faults, delays)
        diffs = compare(root / "ref", root / name) if res["complete"] else ["never completed"]
        chains += 1
        injected += res["kills"]
        identical += not diffs
        print(f"{name}: exit codes {res['codes']}, {res['kills']} kill(s), {diffs or 'identical'}")
    print(json.dumps({"chains": chains, "faults_injected": injected, "chains_byte_identical": identical}))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "launch":
        raise SystemExit(_launch_main(Path(sys.argv[2]), int(sys.argv[3])))
    main(sys.argv[1:])
