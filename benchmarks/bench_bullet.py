"""Throughput of the pybullet Escape Room and where a step's time goes.

Runs ER(N, M) episodes of ``max_steps`` random joint actions (the worst case: no episode
ends early, and most steps move some robot) for each batch size B and reports, as medians
over repeats:

* simulated env-steps per second (room-steps: B per ``env.step`` call) and wall time of one
  episode per room;
* the split of one ``env.step``: physics (``stepSimulation``), controller + state reading
  (the rest of the drive loop: numpy maths, pose / joint reads, motor commands), core (rules,
  zones, tensors) and the TorchRL wrapper (``EnvBase.step`` around the core).

The split comes from timing wrappers installed on the env instance; the library code has no
instrumentation. Usage::

    python benchmarks/bench_bullet.py                      # B = 1, 8, 32, ER(2,1)
    python benchmarks/bench_bullet.py --batch-sizes 1 4 --n-agents 3 --min-at-lever 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from pimbot_rl import keys
from pimbot_rl.envs.bullet import BulletEscapeRoomEnv


class _Timer:
    """Accumulates wall and CPU seconds spent in the wrapped callable."""

    def __init__(self, fn: Callable) -> None:
        self.fn, self.wall, self.calls = fn, 0.0, 0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.wall += time.perf_counter() - t0
            self.calls += 1


def bench(
    batch: int, n_agents: int, min_at_lever: int, episodes: int, repeats: int, layout: str, seed: int = 0
) -> dict[str, float]:
    env = BulletEscapeRoomEnv(n_agents, min_at_lever, batch_size=(batch,) if batch > 1 else (), layout=layout)
    core = env.core
    physics = core._step_sim = _Timer(core._step_sim)
    drive = core._drive = _Timer(core._drive)
    core_step = core.step = _Timer(core.step)
    gen = torch.Generator().manual_seed(seed)
    shape = (*env.batch_size, n_agents)
    rows = []
    for _ in range(repeats + 1):  # the first repeat warms up and is dropped
        for timer in (physics, drive, core_step):
            timer.wall, timer.calls = 0.0, 0
        wall = cpu = 0.0
        ticks = 0
        for _ in range(episodes):
            td = env.reset()
            for _ in range(env.max_steps):
                td.set(keys.ACTION, torch.randint(0, 3, shape, generator=gen))
                t0, c0 = time.perf_counter(), time.process_time()
                td = env.step(td)
                wall += time.perf_counter() - t0
                cpu += time.process_time() - c0
                ticks += core.last_step_info["ticks"]
                td = td.get("next")
        n_calls = episodes * env.max_steps
        rows.append(
            {
                "steps_per_s": n_calls * batch / wall,
                "cpu_steps_per_s": n_calls * batch / cpu,
                "ms_per_call": 1e3 * wall / n_calls,
                "episode_ms_per_room": 1e3 * wall / episodes / batch,
                "physics": physics.wall / wall,
                "control": (drive.wall - physics.wall) / wall,
                "core": (core_step.wall - drive.wall) / wall,
                "wrapper": (wall - core_step.wall) / wall,
                "ticks": ticks / n_calls,
            }
        )
    env.close()
    return {k: statistics.median(r[k] for r in rows[1:]) for k in rows[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--n-agents", type=int, default=2)
    parser.add_argument("--min-at-lever", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=8, help="episodes per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--layout", default="lanes", choices=["lanes", "triangle"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {
        b: bench(b, args.n_agents, args.min_at_lever, args.episodes, args.repeats, args.layout)
        for b in args.batch_sizes
    }
    base = results[args.batch_sizes[0]]["episode_ms_per_room"]
    print(
        f"\nER({args.n_agents},{args.min_at_lever}) {args.layout}, random actions, "
        f"{args.repeats} repeats x {args.episodes} episodes x max_steps; medians\n"
    )
    print(
        "| B | env-steps/s (wall) | env-steps/s (CPU) | ms / env.step | episode ms / room "
        "| speed-up / room | physics | controller + reading | core | TorchRL wrapper "
        "| ticks / step |"
    )
    print("|---:" * 11 + "|")
    for b, r in results.items():
        print(
            f"| {b} | {r['steps_per_s']:.0f} | {r['cpu_steps_per_s']:.0f} "
            f"| {r['ms_per_call']:.2f} | {r['episode_ms_per_room']:.2f} "
            f"| {base / r['episode_ms_per_room']:.1f}x | {100 * r['physics']:.0f} % "
            f"| {100 * r['control']:.0f} % | {100 * r['core']:.0f} % "
            f"| {100 * r['wrapper']:.0f} % | {r['ticks']:.1f} |"
        )


if __name__ == "__main__":
    main()
