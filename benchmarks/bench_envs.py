"""Throughput of the batched Escape Room env, with and without TorchRL's wrapper.

Measures ``EscapeRoomEnv(4, 2)`` stepped by ``env.rollout(steps, policy,
break_when_any_done=False)`` with a random policy (a callable that writes a random
``("agents", "action")``; no incentive, i.e. zeros) at several batch sizes, and the raw
core (``env.core.step`` + ``env.core.observe`` on an explicit state dict, the minimum a
trainer driving the core needs) at the same sizes, so the TorchRL overhead is visible.

Every number is the median over ``--repeats`` measurements; each measurement repeats whole
rollouts (or core loops) until at least ``--min-time`` seconds have passed, after
``--warmup`` untimed seconds of the same work (see :func:`_warm_up` for why).

Usage::

    python benchmarks/bench_envs.py                       # full run (~30 s on 2 cores)
    python benchmarks/bench_envs.py --repeats 1 --steps 5 --min-time 0 --warmup 0  # smoke
    python benchmarks/bench_envs.py --json runs/bench_envs.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv

N_AGENTS, MIN_AT_LEVER = 4, 2
DEFAULT_BATCH_SIZES = (1, 64, 1024, 16384)


def random_policy(batch: int, n_agents: int, seed: int = 0) -> Callable:
    """A policy writing uniform random moves into ``("agents", "action")``."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td: TensorDictBase) -> TensorDictBase:
        td.set(keys.ACTION, torch.randint(0, 3, (batch, n_agents), generator=gen))
        return td

    return policy


def _warm_up(run_once: Callable[[], int], seconds: float) -> None:
    """Run untimed for ``seconds``: the first large rollouts pay page faults while the
    allocator grows its heap, and on this VM the first parallel (2-thread) kernels after an
    idle spell run ~10-50x slower for up to a second.
    """
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        run_once()


def _measure(run_once: Callable[[], int], repeats: int, min_time: float) -> list[float]:
    """Seconds per step of ``run_once`` (which returns the number of steps it made)."""
    per_step = []
    for _ in range(repeats):
        steps, start = 0, time.perf_counter()
        while True:
            steps += run_once()
            elapsed = time.perf_counter() - start
            if elapsed >= min_time:
                break
        per_step.append(elapsed / steps)
    return per_step


def _expand(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return mask.view(*mask.shape, *([1] * (like.dim() - mask.dim())))


def bench_rollout(batch: int, steps: int, repeats: int, warmup: float, min_time: float) -> float:
    """Median wall seconds per ``env.step`` inside ``env.rollout``."""
    env = EscapeRoomEnv(N_AGENTS, MIN_AT_LEVER, batch_size=(batch,))
    policy = random_policy(batch, N_AGENTS)

    def run_once() -> int:
        env.rollout(steps, policy, break_when_any_done=False)
        return steps

    _warm_up(run_once, warmup)
    return statistics.median(_measure(run_once, repeats, min_time))


def bench_core(batch: int, steps: int, repeats: int, warmup: float, min_time: float) -> float:
    """Median wall seconds per raw ``core.step`` + ``core.observe`` (with auto-reset)."""
    env = EscapeRoomEnv(N_AGENTS, MIN_AT_LEVER, batch_size=(batch,))
    core = env.core
    gen = torch.Generator().manual_seed(0)
    incentive = torch.zeros(batch, N_AGENTS, N_AGENTS)
    device, shape = torch.device("cpu"), torch.Size([batch])

    def run_once() -> int:
        state = core.initial_state(shape, device, None)
        for _ in range(steps):
            action = torch.randint(0, 3, (batch, N_AGENTS), generator=gen)
            state, out = core.step(state, action, incentive)
            core.observe(state)
            # auto-reset the finished rooms, as the rollout does (same work, no tensordicts)
            done = out.terminated | core.truncated(state)
            fresh = core.initial_state(shape, device, None)
            state = {k: torch.where(_expand(done, v), fresh[k], v) for k, v in state.items()}
        return steps

    _warm_up(run_once, warmup)
    return statistics.median(_measure(run_once, repeats, min_time))


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run every measurement and return the results (also printed as markdown)."""
    torch.set_num_threads(args.threads)
    rows = []
    for batch in args.batch_sizes:
        rollout = bench_rollout(batch, args.steps, args.repeats, args.warmup, args.min_time)
        core = bench_core(batch, args.steps, args.repeats, args.warmup, args.min_time)
        rows.append(
            {
                "batch": batch,
                "rollout_ms_per_step": rollout * 1e3,
                "env_steps_per_s": batch / rollout,
                "agent_steps_per_s": batch * N_AGENTS / rollout,
                "core_ms_per_step": core * 1e3,
                "core_agent_steps_per_s": batch * N_AGENTS / core,
                "wrapper_overhead": rollout / core,
            }
        )
    by_batch = {row["batch"]: row for row in rows}
    ratio = None
    if 1 in by_batch:
        largest = max(by_batch)
        ratio = by_batch[largest]["rollout_ms_per_step"] / by_batch[1]["rollout_ms_per_step"]
    return {
        "env": f"EscapeRoomEnv({N_AGENTS}, {MIN_AT_LEVER})",
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "steps_per_rollout": args.steps,
        "repeats": args.repeats,
        "min_time_s": args.min_time,
        "warmup_s": args.warmup,
        "rows": rows,
        "per_call_ratio_largest_vs_1": ratio,
    }


def to_markdown(result: dict[str, Any]) -> str:
    """The results as a markdown table plus a summary line."""
    lines = [
        f"{result['env']}, torch {result['torch']}, {result['threads']} thread(s) on "
        f"{result['cpu_count']} CPU(s), rollout of {result['steps_per_rollout']} steps, "
        f"median of {result['repeats']}",
        "",
        "| batch | rollout ms/step | env-steps/s | agent-steps/s | core ms/step "
        "| core agent-steps/s | wrapper overhead |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['batch']} | {r['rollout_ms_per_step']:.3f} | {r['env_steps_per_s']:,.0f} "
            f"| {r['agent_steps_per_s']:,.0f} | {r['core_ms_per_step']:.3f} "
            f"| {r['core_agent_steps_per_s']:,.0f} | {r['wrapper_overhead']:.1f}x |"
        )
    if result["per_call_ratio_largest_vs_1"] is not None:
        largest = max(r["batch"] for r in result["rows"])
        lines += [
            "",
            f"per-call (env.step) time at batch {largest} / batch 1: "
            f"{result['per_call_ratio_largest_vs_1']:.1f}x",
        ]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", type=int, nargs="+", default=list(DEFAULT_BATCH_SIZES))
    p.add_argument("--steps", type=int, default=20, help="steps per rollout (default 20)")
    p.add_argument("--repeats", type=int, default=5, help="measurements per point (median)")
    p.add_argument("--warmup", type=float, default=1.0, help="untimed seconds before each measurement")
    p.add_argument("--min-time", type=float, default=0.3, help="seconds per measurement, at least")
    p.add_argument(
        "--threads",
        type=int,
        default=os.cpu_count() or 1,
        help="torch.set_num_threads (default: all CPUs)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or args.warmup < 0 or args.threads < 1:
        p.error("--steps, --repeats and --threads must be >= 1 and --warmup >= 0")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Entry point: run, print the table, optionally write JSON."""
    args = parse_args(argv)
    result = run(args)
    print(to_markdown(result))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
