"""Does ``examples/lio_escape_room.py`` learn ER(2, 1) like the built-in trainer? (a benchmark, not a test)

Runs, one after the other on the same machine, the example script and ``pimbot-rl train
env=er_2_1`` with the same budget (default: the paper's 10 seeds x 25 000 episodes, evaluation
every 100 episodes on 10 episodes per seed) and prints, for each, the median convergence
episode over the seeds (:func:`pimbot_rl.experiments.convergence.convergence_episode`: the first
evaluation whose trailing 5-evaluation mean collective return reaches 0.9 x the optimum 9),
the number of converged seeds, the final success rate (mean over the seeds of the last
evaluation) and the wall time. The issue's bar: median convergence within 20 % of the
trainer's, final success >= 0.9.

Usage::

    python benchmarks/bench_example_vs_trainer.py --out bench_example.json
    python benchmarks/bench_example_vs_trainer.py --seeds 3 --episodes 3000   # a quick look
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pimbot_rl.experiments.convergence import convergence_episode  # noqa: E402

OPTIMUM = 9.0  # ER(2, 1)


def summarise(csv: Path, wall: float) -> dict:
    df = pd.read_csv(csv)
    conv = {
        int(seed): convergence_episode(g.episode, g.collective_return, OPTIMUM)
        for seed, g in df.groupby("seed")
    }
    done = [c for c in conv.values() if c is not None]
    last = df[df.episode == df.episode.max()]
    return {
        "median_convergence": statistics.median(done) if len(done) > len(conv) / 2 else None,
        "converged_seeds": f"{len(done)}/{len(conv)}",
        "convergence_by_seed": conv,
        "final_success": float(last.success_rate.mean()),
        "final_collective_return": float(last.collective_return.mean()),
        "wall_s": round(wall, 1),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--episodes", type=int, default=25_000)
    p.add_argument("--work-dir", default="runs/bench_example")
    p.add_argument("--out", default=None, help="write the summary as JSON here")
    args = p.parse_args()
    work = Path(args.work_dir)
    work.mkdir(parents=True, exist_ok=True)
    results = {}

    t0 = time.time()
    subprocess.run(
        [sys.executable, str(ROOT / "examples" / "lio_escape_room.py"), "--seeds", str(args.seeds),
         "--episodes", str(args.episodes), "--log-dir", str(work / "example"), "--no-wandb"],
        check=True,
    )  # fmt: skip
    results["examples/lio_escape_room.py"] = summarise(work / "example" / "eval.csv", time.time() - t0)

    t0 = time.time()
    subprocess.run(
        [sys.executable, "-m", "pimbot_rl.cli", "train", "env=er_2_1", "algorithm=lio", f"n_seeds={args.seeds}",
         f"episodes={args.episodes}", f"run_dir={work / 'trainer'}", "overwrite=true", "progress=false"],
        check=True,
    )  # fmt: skip
    results["pimbot-rl train"] = summarise(work / "trainer" / "eval.csv", time.time() - t0)

    ex, tr = results["examples/lio_escape_room.py"], results["pimbot-rl train"]
    if ex["median_convergence"] and tr["median_convergence"]:
        ratio = ex["median_convergence"] / tr["median_convergence"]
        results["convergence_ratio_example_over_trainer"] = round(ratio, 3)
        results["within_20_percent"] = abs(ratio - 1) <= 0.2
    results["example_final_success_ge_0.9"] = ex["final_success"] >= 0.9
    for name in ("examples/lio_escape_room.py", "pimbot-rl train"):
        r = results[name]
        print(
            f"{name:30s} median convergence {r['median_convergence']}  converged {r['converged_seeds']}  "
            f"final success {r['final_success']:.2f}  return {r['final_collective_return']:.2f}  wall {r['wall_s']}s"
        )
    print(json.dumps({k: v for k, v in results.items() if not isinstance(v, dict)}))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
