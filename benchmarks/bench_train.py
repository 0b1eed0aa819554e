"""Training throughput of LIO with vectorised seeds (seed-episodes per second).

For every ``n_seeds`` in ``--seeds`` it builds a fresh trainer (reference hyperparameters,
ER(2,1) by default) and times blocks of LIO iterations (no evaluation), reporting the median
block. The "vs sequential" column is the ratio to running the same seeds one after another,
i.e. ``rate(n_seeds) / rate(1)``, measured in the same process, interleaved round-robin so
that machine load hits every configuration alike.

With ``--groups G1 G2 ...`` it times condition groups instead (issue 14): a
:class:`~pimbot_rl.trainers.packed.PackedTrainer` of G jobs x ``--seeds`` seeds each, the jobs
cycling through the paper's conditions (LIO, PC, FI, BP, RP). "vs one group" is
``rate(G) / rate(G1)``: the speed-up of one packed process over training the G jobs one after
another.

Usage::

    python benchmarks/bench_train.py                      # ER(2,1), n_seeds 1, 10, 100
    python benchmarks/bench_train.py --env er_4_2 --seeds 1 10 --json out.json
    python benchmarks/bench_train.py --groups 1 5 --seeds 10 --algorithm lio_reference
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
from pimbot_rl.trainers.packed import PackedTrainer

CONDITIONS = ("none", "partial_communication", "fake_incentive", "bypass_policy", "reverse_policy")


def build_packed(
    env: str, algorithm: str, n_groups: int, n_seeds: int, threads: int, tmp: str
) -> PackedTrainer:
    cfgs = [
        compose_config(
            [
                f"env={env}",
                f"algorithm={algorithm}",
                f"manipulation={CONDITIONS[g % len(CONDITIONS)]}",
                *(
                    ["manipulation.action=1"]
                    if env == "ipd" and CONDITIONS[g % len(CONDITIONS)] == "bypass_policy"
                    else []
                ),
                f"seed={100 * g}",
                f"n_seeds={n_seeds}",
                f"threads={threads}",
                f"run_dir={tmp}/bench_{env}_g{n_groups}_{g}",
                "progress=false",
                "overwrite=true",
            ]
        )
        for g in range(n_groups)
    ]
    return PackedTrainer(cfgs)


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
    p.add_argument(
        "--groups",
        type=int,
        nargs="+",
        default=None,
        help="condition groups per process (uses the first --seeds)",
    )
    p.add_argument("--iterations", type=int, default=100, help="iterations per timed block")
    p.add_argument("--repeats", type=int, default=7, help="timed blocks per configuration (median)")
    p.add_argument("--warmup", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--tmp", default="/tmp")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    if args.groups:
        n = args.seeds[0]
        trainers = {
            g: build_packed(args.env, args.algorithm, g, n, args.threads, args.tmp) for g in args.groups
        }
    else:
        trainers = {s: build(args.env, args.algorithm, s, args.threads, args.tmp) for s in args.seeds}
    for tr in trainers.values():
        for _ in range(args.warmup):
            tr.iteration()
    blocks: dict[int, list[float]] = {s: [] for s in trainers}
    for _ in range(args.repeats):
        for s, tr in trainers.items():  # round-robin: load hits every configuration alike
            t0 = time.perf_counter()
            for _ in range(args.iterations):
                tr.iteration()
                tr.episode += tr.cfg.episodes_per_iter
            blocks[s].append(time.perf_counter() - t0)
    rows = []
    keys = list(trainers)
    first = keys[0]
    for k in keys:
        sec = statistics.median(blocks[k])
        rate = trainers[k].n_seeds * args.iterations / sec
        rows.append(
            {
                "key": k,
                "rows": trainers[k].n_seeds,
                "ms_per_iteration": 1e3 * sec / args.iterations,
                "seed_episodes_per_s": rate,
            }
        )
    base = rows[0]["seed_episodes_per_s"]
    for r in rows:
        r["ratio"] = None if (not args.groups and first != 1) else r["seed_episodes_per_s"] / base
    what = "condition groups" if args.groups else "seeds"
    print(
        f"LIO training throughput, {args.env}, {args.algorithm}, {args.threads} thread(s), "
        f"median of {args.repeats} blocks x {args.iterations} iterations (episodes/iteration/seed = 1)"
        + (f", {args.seeds[0]} seeds per group" if args.groups else "")
        + "\n"
    )
    col = "groups x seeds" if args.groups else "n_seeds"
    vs = f"vs {first} group" if args.groups else "vs sequential seeds"
    print(f"| {col} | ms / iteration | seed-episodes / s | {vs} |")
    print("|---:|---:|---:|---:|")
    for r in rows:
        label = f"{r['key']} x {args.seeds[0]}" if args.groups else str(r["key"])
        ratio = "n/a" if r["ratio"] is None else f"{r['ratio']:.1f}x"
        print(f"| {label} | {r['ms_per_iteration']:.2f} | {r['seed_episodes_per_s']:.0f} | {ratio} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "axis": what, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
