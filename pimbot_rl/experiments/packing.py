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
directory; the pack's log is ``<log_dir>/pack_<k>.log``.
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


@dataclass
class Pack:
    """Jobs (configs, with their run dirs) that train in one process."""

    cfgs: list[Any]
    cost: float

    @property
    def rows(self) -> int:
        """Rows of the pack's batch (its jobs' seeds)."""
        return sum(len(c.seed_list) for c in self.cfgs)


def _resume_episode(cfg) -> int:
    """The episode ``cfg``'s run resumes from (0 for a fresh one), from its ``status.json``."""
    from pimbot_rl.trainers.io import read_status

    run_dir = Path(cfg.run_dir)
    if not cfg.resume or not (run_dir / "checkpoint.pt").exists():
        return 0
    try:
        status = read_status(run_dir) or {}
    except (OSError, ValueError):
        status = {}
    ep = status.get("last_checkpoint_episode")
    return int(ep) if isinstance(ep, int) else -1  # unknown: a pack of its own


def _cost(cfgs: Sequence[Any]) -> float:
    """A rough relative cost of a pack: per-call work grows with the agents, calls with episodes."""
    c = cfgs[0]
    rows = sum(len(x.seed_list) for x in cfgs)
    n = c.env.n_agents
    per_call = n * n * (2.0 if c.algorithm.incentive_update == "coupled" and n > 2 else 1.0)
    return c.episodes * per_call * (1.0 + rows / 100.0)


def plan_packs(cfgs: Sequence[Any], max_rows: int = DEFAULT_MAX_ROWS, workers: int = 1) -> list[Pack]:
    """Group ``cfgs`` into packs, the costliest first.

    Each pack has at most ``max_rows`` rows unless one job alone is larger. With fewer packs
    than ``workers``, the costliest packs are halved (while they hold two jobs or more), so
    that no core idles.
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
    while len(packs) < workers:
        packs.sort(key=lambda p: -p.cost)
        big = next((p for p in packs if len(p.cfgs) > 1), None)
        if big is None:
            break
        packs.remove(big)
        half = len(big.cfgs) // 2
        packs += [
            Pack(big.cfgs[:half], _cost(big.cfgs[:half])),
            Pack(big.cfgs[half:], _cost(big.cfgs[half:])),
        ]
    return sorted(packs, key=lambda p: -p.cost)


def run_packs(
    cfgs: Sequence[Any],
    log_dir: Path,
    *,
    workers: int | None = None,
    max_rows: int = DEFAULT_MAX_ROWS,
    echo: Callable[[str], None] = print,
) -> dict[str, dict[str, Any]]:
    """Train ``cfgs`` as packs in up to ``workers`` processes (default: one per core).

    Returns ``{run_dir: {"status": "complete" | "failed", "wall_s": ..., "pack": k, ...}}``.
    """
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    workers = workers or max(1, os.cpu_count() or 1)
    packs = plan_packs(cfgs, max_rows, workers)
    echo(
        f"{len(cfgs)} job(s) in {len(packs)} pack(s) of {', '.join(str(len(p.cfgs)) for p in packs)} "
        f"job(s), {workers} at a time"
    )
    results: dict[str, dict[str, Any]] = {}
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(_run_pack, k, p, log_dir): (k, p) for k, p in enumerate(packs)}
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
    with open(log_dir / f"pack_{k}.log", "w") as log:
        log.write(" ".join(cmd) + "\n" + "".join(f"  job {c.run_dir}\n" for c in pack.cfgs))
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
            r = {
                "status": "failed",
                "error": f"the pack's process exited {proc.returncode} (see pack_{k}.log)",
            }
        results[str(c.run_dir)] = {**r, "wall_s": wall, "pack": k, "pack_jobs": len(pack.cfgs)}
    return results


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
