"""Run many jobs as few processes: jobs that can share a batch train as one pack.

The jobs of a grid or a sweep that differ only in their condition and seeds (see
:func:`pimbot_rl.trainers.packed.pack_key`) train as row blocks of one
:class:`~pimbot_rl.trainers.packed.PackedTrainer`. :func:`plan_packs` groups them (and
keeps apart jobs resuming from different episodes, which cannot share a batch), splits packs
larger than ``max_rows`` rows, and orders them longest first; :func:`run_packs` runs up to
``workers`` packs at once, each in its own process with one torch thread, and returns what
became of every job. ``reproduce`` (its default launcher) and the Hydra launcher
``hydra/launcher=packed`` both go through here.

A pack's process is ``python -m pimbot_rl.experiments.packing PACK.json``: it trains the
configs listed in the file and writes ``PACK.result.json``. Every job keeps its own run
directory; the pack's log is ``<log_dir>/pack_<k>.log`` (each launch appends to it).

**The plan is recorded.** ``<log_dir>/plan.json`` holds every pack's jobs in row order (run
directories relative to ``log_dir``). A re-launch after a kill trains the unfinished jobs in
exactly those packs again, whatever the number of workers or ``max_rows`` now: a job's floats
depend on the batch it shares (docs/SWEEPS.md), so only the same packs give the
uninterrupted run's ``eval.csv``. A job that failed on its own (status ``failed``) leaves its
recorded pack, as it left it when it failed; jobs new to the sweep are planned among
themselves and added to the record. A damaged ``plan.json`` is an error that names it.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: a pack larger than this many rows (seeds summed over its jobs) is split: beyond a few hundred
#: rows the per-call cost no longer amortises and two processes finish sooner than one
DEFAULT_MAX_ROWS = 200


#: the file of ``log_dir`` that records the packs of a sweep (:func:`run_packs`)
PLAN_FILE = "plan.json"


class PlanError(RuntimeError):
    """A sweep's recorded plan (``plan.json``) cannot be read; the message names the file."""


@dataclass
class Pack:
    """Jobs (configs, with their run dirs) that train in one process; ``id`` names its files."""

    cfgs: list[Any]
    cost: float
    id: int = -1

    @property
    def rows(self) -> int:
        """Rows of the pack's batch (its jobs' seeds)."""
        return sum(len(c.seed_list) for c in self.cfgs)


def _resume_episode(cfg) -> int:
    """The episode ``cfg``'s run resumes from (0 for a fresh one), read from its checkpoint.

    -1 when the checkpoint cannot be read: the job then gets a pack of its own, where the
    trainer reports what is wrong with it.
    """
    from pimbot_rl.trainers.io import CheckpointError, load_checkpoint

    ckpt = Path(cfg.run_dir) / "checkpoint.pt"
    if not cfg.resume or not ckpt.exists():
        return 0
    try:
        return int(load_checkpoint(ckpt)["episode"])
    except (CheckpointError, KeyError, TypeError, ValueError):
        return -1


#: the fixed cost of a pack's process (seconds): start-up, building, the last evaluation
PACK_START_S = 10.0


def _cost(cfgs: Sequence[Any]) -> float:
    """The estimated wall time of a pack (seconds on one core of the 2-core machine it was measured on).

    An iteration costs a fixed part (the per-call overhead of one LIO or PG iteration, the
    same for every room), a part per row (growing as N^1.6: the agents' networks and the N²
    incentive matrix) and a part per job (each job's transforms run on its own rows, and a pack of many
    small jobs pays for each). A pack's process also pays :data:`PACK_START_S` once.
    Calibrated on the lio grid's packs (``PackedTrainer.iteration``, CPU ms, one thread, 2026-12
    VM): ER(2,1) 11.6 ms for 1 job × 10 rows, 14.3 for 1 × 50, 29 for 9 × 90 and 52 for
    18 × 180; ER(4,x) 13 for 1 × 10, 23 for 1 × 50, 33 for 5 × 50 and 55 for 10 × 100; the
    IPD 10 for 1 × 10 and 15 for 5 × 50; independent PG on ER(2,1) 3.3 for 1 × 10 and 5.2 for
    1 × 50. The coupled update of ``lio_reference`` at N > 2 (N sequential ``create_graph``
    lookaheads) counts 2.3× (measured on an earlier calibration). Only the ratios between
    packs matter (:func:`plan_packs`).
    """
    from pimbot_rl.learners import learner_class

    c = cfgs[0]
    rows = sum(len(x.seed_list) for x in cfgs)
    n = c.env.n_agents
    fixed, per_row, per_job = learner_class(c.algorithm.name).iteration_cost(c)  # at two agents
    per_row, per_job = per_row * (n / 2) ** 1.6, per_job * (n / 2) ** 0.55
    if c.env.kind == "ipd":  # its networks are a quarter of the Escape Room's
        fixed, per_row, per_job = 0.9 * fixed, 0.3 * per_row, 0.8 * per_job
    ms = fixed + per_row * rows + per_job * len(cfgs)
    return PACK_START_S + c.episodes * ms / 1e3


def makespan(packs: Sequence[Pack], workers: int) -> float:
    """The estimated wall time of running ``packs`` in order, each on the first free one of ``workers``."""
    free = [0.0] * max(1, workers)
    for p in packs:
        i = free.index(min(free))
        free[i] += p.cost
    return max(free)


def _halves(p: Pack) -> list[Pack]:
    half = len(p.cfgs) // 2
    return [Pack(p.cfgs[:half], _cost(p.cfgs[:half])), Pack(p.cfgs[half:], _cost(p.cfgs[half:]))]


def plan_packs(cfgs: Sequence[Any], max_rows: int = DEFAULT_MAX_ROWS, workers: int = 1) -> list[Pack]:
    """Group ``cfgs`` into packs, the costliest first.

    Each pack has at most ``max_rows`` rows unless one job alone is larger. Then, while halving
    a pack (of two jobs or more) shortens the estimated wall time of the whole plan on
    ``workers`` cores (:func:`makespan`: packs run costliest first, each on the first free
    core), or leaves it unchanged while a core would idle, the pack whose halving shortens it
    most is halved. A big pack that would finish long after the others is split across the
    cores, and packs are not split for nothing (a split pays the fixed per-iteration cost twice).
    """
    from pimbot_rl.trainers.packed import pack_key

    groups: dict[tuple[str, int], list[Any]] = {}
    for c in cfgs:
        ep = _resume_episode(c)
        key = pack_key(c) if ep >= 0 else f"alone:{c.run_dir}"
        groups.setdefault((key, ep), []).append(c)
    packs: list[Pack] = []
    for members in groups.values():
        rows = sum(len(c.seed_list) for c in members)
        n_split = max(1, math.ceil(rows / max_rows))
        per = math.ceil(len(members) / n_split)
        for i in range(0, len(members), per):
            part = members[i : i + per]
            packs.append(Pack(part, _cost(part)))

    def order(ps: list[Pack]) -> list[Pack]:
        return sorted(ps, key=lambda p: -p.cost)

    packs = order(packs)
    while workers > 1:
        span = makespan(packs, workers)
        best, best_span = None, math.inf
        for i, p in enumerate(packs):
            if len(p.cfgs) < 2:
                continue
            trial = order([*packs[:i], *_halves(p), *packs[i + 1 :]])
            t = makespan(trial, workers)
            if t < best_span:
                best, best_span = trial, t
        # a split that shortens the plan, or one that costs no wall time while a core would idle
        # (it lets a later split shorten it: two equal packs on 16 cores need both halved)
        idle = len(packs) < workers
        if best is None or not (best_span < span * (1 - 1e-3) or (idle and best_span <= span * (1 + 1e-3))):
            break
        packs = best
    return packs


def _plan_key(cfg, log_dir: Path) -> str:
    """A job's name in ``plan.json``: its run directory relative to ``log_dir`` (the sweep may move)."""
    return os.path.relpath(Path(cfg.run_dir).absolute(), log_dir.absolute())


def read_plan(path: Path) -> list[tuple[int, list[str]]]:
    """The packs recorded in ``path`` as ``(id, [job key, ...])``; empty if there is no record.

    Raises:
        PlanError: the file exists but is not a plan written by :func:`run_packs`.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    except (OSError, UnicodeDecodeError) as err:
        raise PlanError(f"{path} could not be read ({err}); delete it to plan the packs anew") from None
    try:
        data = json.loads(text)
        packs = [(int(p["id"]), [str(j) for j in p["jobs"]]) for p in data["packs"]]
        if data.get("format") != 1 or any(not isinstance(p["jobs"], list) for p in data["packs"]):
            raise ValueError("unknown format")
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise PlanError(
            f"{path} is damaged ({type(err).__name__}: {err}); delete it to plan the packs anew (the "
            "re-launched jobs may then share other batches than before, and so differ from an "
            "uninterrupted run in the float rounding)"
        ) from None
    return packs


def _write_plan(path: Path, packs: Sequence[tuple[int, list[str]]]) -> None:
    from pimbot_rl.runfiles import atomic_write_text

    doc = {"format": 1, "packs": [{"id": k, "jobs": jobs} for k, jobs in packs]}
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def _failed_alone(cfg) -> bool:
    """Whether the job's own run failed (it leaves its recorded pack, as it did when it failed)."""
    from pimbot_rl.runfiles import read_status

    return (read_status(cfg.run_dir) or {}).get("status") == "failed"


def replay_plan(
    cfgs: Sequence[Any],
    recorded: Sequence[tuple[int, list[str]]],
    log_dir: Path,
    max_rows: int = DEFAULT_MAX_ROWS,
    workers: int = 1,
) -> tuple[list[Pack], list[tuple[int, list[str]]]]:
    """The packs of ``cfgs``: the ``recorded`` ones first (their jobs among ``cfgs``), then new ones.

    Returns the packs to train (costliest first) and the record to keep (``recorded`` with the
    new packs appended). A recorded pack keeps its jobs' order (their rows); a job whose own run
    failed, or which no longer shares the pack's key (its config changed), is planned anew.
    """
    from pimbot_rl.trainers.packed import pack_key

    by_key = {_plan_key(c, log_dir): c for c in cfgs}
    used: set[str] = set()
    packs: list[Pack] = []
    for pid, jobs in recorded:
        members = [by_key[j] for j in jobs if j in by_key and j not in used and not _failed_alone(by_key[j])]
        if not members:
            continue
        same = [c for c in members if pack_key(c) == pack_key(members[0])]
        packs.append(Pack(same, _cost(same), pid))
        used.update(_plan_key(c, log_dir) for c in same)
    rest = [c for k, c in by_key.items() if k not in used]
    record = [(pid, list(jobs)) for pid, jobs in recorded]
    next_id = max((pid for pid, _ in recorded), default=-1) + 1
    for p in plan_packs(rest, max_rows, workers):
        p.id, next_id = next_id, next_id + 1
        record.append((p.id, [_plan_key(c, log_dir) for c in p.cfgs]))
        packs.append(p)
    return sorted(packs, key=lambda p: -p.cost), record


def run_packs(
    cfgs: Sequence[Any],
    log_dir: Path,
    *,
    workers: int | None = None,
    max_rows: int = DEFAULT_MAX_ROWS,
    echo: Callable[[str], None] = print,
) -> dict[str, dict[str, Any]]:
    """Train ``cfgs`` as packs in up to ``workers`` processes (default: one per core).

    The packs are those recorded in ``log_dir/plan.json`` for the jobs it knows (a re-launch
    trains every job in its first launch's pack), planned (:func:`plan_packs`) for the others.

    Returns ``{run_dir: {"status": "complete" | "failed", "wall_s": ..., "pack": k, ...}}``.

    Raises:
        PlanError: ``log_dir/plan.json`` is damaged.
    """
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    workers = workers or max(1, os.cpu_count() or 1)
    plan_path = log_dir / PLAN_FILE
    recorded = read_plan(plan_path)
    packs, record = replay_plan(cfgs, recorded, log_dir, max_rows, workers)
    if record != recorded:
        _write_plan(plan_path, record)
    recorded_ids = {pid for pid, _ in recorded}
    replayed = sum(p.id in recorded_ids for p in packs)
    echo(
        f"{len(cfgs)} job(s) in {len(packs)} pack(s) of {', '.join(str(len(p.cfgs)) for p in packs)} "
        f"job(s), {workers} at a time"
        + (f" ({replayed} pack(s) as recorded in {log_dir.name}/{PLAN_FILE})" if replayed else "")
    )
    results: dict[str, dict[str, Any]] = {}
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(_run_pack, p.id, p, log_dir): (p.id, p) for p in packs}
        for fut in as_completed(futures):
            k, pack = futures[fut]
            res = fut.result()
            results.update(res)
            ok = sum(r["status"] == "complete" for r in res.values())
            wall = max((r.get("wall_s", 0.0) for r in res.values()), default=0.0)
            echo(
                f"pack {k}: {ok}/{len(pack.cfgs)} job(s) complete, {pack.rows} rows "
                f"({wall:.0f} s, log {log_dir.name}/pack_{k}.log)"
            )
    return results


def _run_pack(k: int, pack: Pack, log_dir: Path) -> dict[str, dict[str, Any]]:
    spec = log_dir / f"pack_{k}.json"
    spec.write_text(json.dumps([c.to_dict() for c in pack.cfgs], indent=1))
    out = spec.with_suffix(".result.json")
    out.unlink(missing_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", WANDB_MODE="offline")
    cmd = [sys.executable, "-m", "pimbot_rl.experiments.packing", str(spec)]
    t0 = time.perf_counter()
    with open(log_dir / f"pack_{k}.log", "a") as log:  # a re-launch's log follows the first's
        log.write(
            f"=== {time.strftime('%Y-%m-%d %H:%M:%S')}: "
            + " ".join(cmd)
            + "\n"
            + "".join(f"  job {c.run_dir}\n" for c in pack.cfgs)
        )
        log.flush()
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, check=False)
    wall = time.perf_counter() - t0
    try:
        done = json.loads(out.read_text())
    except (OSError, ValueError):
        done = {}
    results = {}
    for c in pack.cfgs:
        r = done.get(str(c.run_dir))
        if r is None:
            how = (
                f"was killed by {_signal_name(-proc.returncode)}"
                if proc.returncode < 0
                else f"exited {proc.returncode}"
            )
            r = {"status": "failed", "error": f"the pack's process {how} (see pack_{k}.log)"}
        results[str(c.run_dir)] = {**r, "wall_s": wall, "pack": k, "pack_jobs": len(pack.cfgs)}
    return results


def _signal_name(signum: int) -> str:
    import signal

    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pimbot_rl.experiments.packing PACK.json``: train the pack, write its results."""
    import torch

    from pimbot_rl.config.schema import TrainConfig
    from pimbot_rl.trainers.packed import train_packed

    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m pimbot_rl.experiments.packing PACK.json", file=sys.stderr)
        return 2
    spec = Path(args[0])
    cfgs = [TrainConfig.from_dict(d).validate() for d in json.loads(spec.read_text())]
    torch.set_num_threads(1)
    results: dict[str, dict[str, Any]] = {}
    code = 0
    try:
        for run_dir, r in train_packed(cfgs).items():
            results[run_dir] = {
                k: v for k, v in r.items() if k in ("status", "error", "episode", "wall_time_s")
            }
            code = code or (0 if r["status"] == "complete" else 3)
    except KeyboardInterrupt:
        code = 130
    finally:
        spec.with_suffix(".result.json").write_text(json.dumps(results, indent=1))
    return code


if __name__ == "__main__":
    raise SystemExit(main())
