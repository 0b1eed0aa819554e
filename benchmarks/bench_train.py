"""Training throughput of LIO with vectorised seeds (seed-episodes per second).

For every ``n_seeds`` in ``--seeds`` it builds a fresh trainer (reference hyperparameters,
ER(2,1) by default) and times blocks of LIO iterations (no evaluation), reporting the median
block. The "vs sequential" column is the ratio to running the same seeds one after another,
i.e. ``rate(n_seeds) / rate(1)``, measured in the same process, interleaved round-robin so
that machine load hits every configuration alike.

Usage::

    python benchmarks/bench_train.py                      # ER(2,1), n_seeds 1, 10, 100
    python benchmarks/bench_train.py --env er_4_2 --seeds 1 10 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pimbot_rl.config import compose_config
from pimbot_rl.trainers import Trainer


def build(env: str, algorithm: str, n_seeds: int, threads: int, tmp: str) -> Trainer:
    cfg = compose_config(
        [
            f"env={env}",
            f"algorithm={algorithm}",
            f"n_seeds={n_seeds}",
            f"threads={threads}",
            f"run_dir={tmp}/bench_{env}_{n_seeds}",
            "progress=false",
            "overwrite=true",
        ]
    )
    return Trainer(cfg)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="er_2_1")
    p.add_argument("--algorithm", default="lio")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 10, 100])
    p.add_argument("--iterations", type=int, default=100, help="iterations per timed block")
    p.add_argument("--repeats", type=int, default=7, help="timed blocks per configuration (median)")
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--tmp", default="/tmp")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    trainers = {s: build(args.env, args.algorithm, s, args.threads, args.tmp) for s in args.seeds}
    for tr in trainers.values():
        for _ in range(args.warmup):
            tr.iteration()
    blocks: dict[int, list[float]] = {s: [] for s in args.seeds}
    for _ in range(args.repeats):
        for s, tr in trainers.items():  # round-robin: load hits every configuration alike
            t0 = time.perf_counter()
            for _ in range(args.iterations):
                tr.iteration()
                tr.episode += tr.cfg.episodes_per_iter
            blocks[s].append(time.perf_counter() - t0)
    rows = []
    base = None
    for s in args.seeds:
        sec = statistics.median(blocks[s])
        rate = s * args.iterations / sec
        base = rate if s == args.seeds[0] and s == 1 else base
        rows.append(
            {
                "n_seeds": s,
                "ms_per_iteration": 1e3 * sec / args.iterations,
                "seed_episodes_per_s": rate,
                "vs_sequential": None if base is None else rate / base,
            }
        )
    print(
        f"LIO training throughput, {args.env}, {args.algorithm}, {args.threads} thread(s), "
        f"median of {args.repeats} blocks x {args.iterations} iterations (episodes/iteration/seed = 1)\n"
    )
    print("| n_seeds | ms / iteration | seed-episodes / s | vs sequential seeds |")
    print("|---:|---:|---:|---:|")
    for r in rows:
        vs = "n/a" if r["vs_sequential"] is None else f"{r['vs_sequential']:.1f}x"
        print(f"| {r['n_seeds']} | {r['ms_per_iteration']:.2f} | {r['seed_episodes_per_s']:.0f} | {vs} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
