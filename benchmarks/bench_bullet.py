"""Speed and accuracy of the pybullet Escape Room, before and after, in one run.

Every ``--physics`` setting is a preset of :data:`~pimbot_rl.envs.bullet.core.PHYSICS_PRESETS`
(``v0``: the robot room as first released; ``fast``: the default; ``lite``: fast with the
collision filter, sphere wheels and 12 Hz; ``planar``: lite's 12 Hz control with the planar
robot model instead of Bullet's multibody) with optional overrides,
``NAME[,option=value...]``, e.g. ``fast,control_substeps=1``. The first setting is the
reference the others are compared with.

Speed
    ER(N, M) episodes of ``max_steps`` random joint actions (the worst case: no episode ends
    early, and most steps move some robot), the same actions for every setting, at each batch
    size B. The settings take turns within every repeat, so a load change on the machine hits
    them alike; the table shows medians over the repeats of the wall time of one episode per
    room (``core``: ``BulletEscapeRoomCore.step``, what the trainer and the evaluation call;
    ``env``: ``BulletEscapeRoomEnv.step``, with TorchRL's wrapper), the CPU time of the core
    (what the wall time would be on an idle core: on a shared machine the wall time also
    counts the waits for a CPU), the split of a core step's CPU time into physics
    (``stepSimulation``, or the planar model's step), controller (the rest of the drive loop: the control maths, pose and
    joint reads, motor commands, sleeping and freezing) and the rest of the core (rules,
    zones, tensors), and the control ticks per step (of the batch's longest room).

Accuracy (``--accuracy``)
    Random action sequences from random start zones (``--accuracy-rooms`` rooms x
    ``max_steps`` steps, lanes and triangle layouts), the same for every setting, against the
    abstract room and against the reference setting. *abstract*: of the room-steps compared
    (a room is compared until its zones first differ from the abstract room's), how many had a
    collision or block, and how many of those changed the outcome (zones, rewards, door,
    termination); a changed outcome without a collision or block would be a bug. *vs
    reference*: of the room-steps where both settings still agree with each other, the share
    with the same zones, and the median / 99th percentile of the distance between the robots'
    positions, and of the relative difference of a moving robot's energy and distance.

Usage::

    python benchmarks/bench_bullet.py                      # v0 vs fast, ER(2,1) and ER(4,2), B = 1, 8
    python benchmarks/bench_bullet.py --physics v0 fast lite planar --accuracy
    python benchmarks/bench_bullet.py --accuracy --physics v0 fast "fast,control_substeps=1"
    python benchmarks/bench_bullet.py --rooms 4,3 --batch-sizes 1 --layout triangle
    PYTHONPATH=OLD_CHECKOUT python benchmarks/bench_bullet.py --physics default   # an older version
"""

from __future__ import annotations

import argparse
import ast
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

import pimbot_rl.envs.bullet.core as bullet_core
from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.envs.bullet import BulletEscapeRoomEnv

OUTCOME = (keys.POSITION, keys.REWARD, keys.TERMINATED, keys.DOOR_OPEN)


class _Timer:
    """Accumulates the wall seconds spent in the wrapped callable."""

    def __init__(self, fn: Callable) -> None:
        self.fn, self.wall, self.cpu = fn, 0.0, 0.0

    def __call__(self, *args, **kwargs):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.wall += time.perf_counter() - t0
            self.cpu += time.process_time() - c0


def parse_setting(spec: str) -> tuple[str, dict]:
    """``"fast,control_substeps=1"`` -> ``("fast,control_substeps=1", {"physics": "fast", ...})``;
    ``"default"``: the constructor's defaults (also for code without presets, e.g. an older
    checkout on ``PYTHONPATH``)."""
    name, *overrides = spec.split(",")
    options: dict = {} if name == "default" else {"physics": name}
    for o in overrides:
        k, _, v = o.partition("=")
        options[k.strip()] = ast.literal_eval(v.strip())
    return spec, options


# ------------------------------------------------------------------------------ speed
class _Bench:
    """One env of one setting, with timers on the drive loop and the physics step."""

    def __init__(self, room: tuple[int, int], batch: int, layout: str, options: dict) -> None:
        self.env = BulletEscapeRoomEnv(
            *room, batch_size=(batch,) if batch > 1 else (), layout=layout, **options
        )
        self.core = self.env.core
        self.batch, self.n = batch, room[0]
        self.core_step = self.core.step = _Timer(self.core.step)
        self.rows: list[dict] = []

    def run(self, episodes: int, seed: int) -> None:
        env, core = self.env, self.core
        gen = torch.Generator().manual_seed(seed)
        shape = (*env.batch_size, self.n)
        drive = _Timer(bullet_core.drive)
        bullet_core.drive = drive
        td = env.reset()  # (builds the world on the first call)
        physics = core.world.step_simulation = _Timer(core.world.step_simulation)
        try:
            self.core_step.wall = self.core_step.cpu = wall = 0.0
            ticks = 0
            for _ in range(episodes):
                td = env.reset()
                for _ in range(env.max_steps):
                    td.set(keys.ACTION, torch.randint(0, 3, shape, generator=gen))
                    t0 = time.perf_counter()
                    td = env.step(td)
                    wall += time.perf_counter() - t0
                    ticks += core.last_step_info["ticks"]
                    td = td.get("next")
        finally:
            bullet_core.drive = drive.fn
            core.world.step_simulation = physics.fn
        n_steps = episodes * env.max_steps
        core_wall, core_cpu = self.core_step.wall, self.core_step.cpu
        self.rows.append(
            {
                "env_ms": 1e3 * wall / episodes / self.batch,
                "core_ms": 1e3 * core_wall / episodes / self.batch,
                "core_cpu_ms": 1e3 * core_cpu / episodes / self.batch,
                "physics": physics.cpu / core_cpu,
                "control": (drive.cpu - physics.cpu) / core_cpu,
                "rest": (core_cpu - drive.cpu) / core_cpu,
                "ticks": ticks / n_steps,
            }
        )

    def median(self) -> dict[str, float]:
        return {k: statistics.median(r[k] for r in self.rows[1:]) for k in self.rows[0]}


def speed(args, settings: list[tuple[str, dict]]) -> None:
    print(
        f"\nspeed: {args.layout} layout, random actions, {args.repeats} repeats x {args.episodes} episodes "
        f"x max_steps, settings taking turns; medians over the repeats\n"
    )
    print(
        "| room | B | setting | core ms / episode / room | speed-up | core CPU ms | speed-up "
        "| env ms / episode / room | speed-up | physics | controller | rest of core | control ticks / step |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for room in args.rooms:
        for batch in args.batch_sizes:
            benches = [_Bench(room, batch, args.layout, opts) for _, opts in settings]
            for r in range(args.repeats + 1):  # the first repeat warms up and is dropped
                for b in benches:
                    b.run(args.episodes, seed=1000 * r + batch)
            res = [b.median() for b in benches]
            for (name, _), m in zip(settings, res):
                print(
                    f"| ER({room[0]},{room[1]}) | {batch} | `{name}` | {m['core_ms']:.2f} "
                    f"| {res[0]['core_ms'] / m['core_ms']:.1f}x | {m['core_cpu_ms']:.2f} "
                    f"| {res[0]['core_cpu_ms'] / m['core_cpu_ms']:.1f}x | {m['env_ms']:.2f} "
                    f"| {res[0]['env_ms'] / m['env_ms']:.1f}x | {100 * m['physics']:.0f} % "
                    f"| {100 * m['control']:.0f} % | {100 * m['rest']:.0f} % | {m['ticks']:.1f} |"
                )
            for b in benches:
                b.env.close()


# --------------------------------------------------------------------------- accuracy
def _episode(env, starts_seed: int, actions: torch.Tensor) -> list:
    """Per step: (next td, collided-or-blocked per room) of one batch of sequences."""
    env.set_seed(starts_seed)
    td = env.reset()
    out = []
    for a in actions:
        td = td.clone()
        td.set(keys.ACTION, a)
        nxt = env.step(td).get("next")
        disturbed = torch.zeros(env.batch_size, dtype=torch.bool)
        if isinstance(env, BulletEscapeRoomEnv):
            collided = torch.as_tensor(env.core.last_step_info["collided"]).reshape(*env.batch_size, -1)
            disturbed = collided.any(-1) | nxt.get(keys.BLOCKED).reshape(*env.batch_size, -1).any(-1)
        out.append((nxt, disturbed, None if not isinstance(env, BulletEscapeRoomEnv) else env.state["pose"]))
        td = nxt
    return out


def _same(a, b) -> torch.Tensor:
    same = torch.ones(a.batch_size, dtype=torch.bool)
    for key in OUTCOME:
        same &= (a.get(key) == b.get(key)).reshape(*a.batch_size, -1).all(-1)
    return same


def accuracy(args, settings: list[tuple[str, dict]]) -> None:
    n_rooms = args.accuracy_rooms
    print(
        f"\naccuracy: {n_rooms} random {5}-step sequences from random starts per room and layout; "
        f"reference `{settings[0][0]}`\n"
    )
    print(
        "| room | layout | setting | room-steps vs abstract | with collision/block | changed outcome "
        "| changed w/o collision | same zones as ref | Δposition median / p99 (m) "
        "| Δenergy median / p99 | Δdistance median / p99 |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for room in args.rooms:
        for layout in ("lanes", "triangle"):
            gen = torch.Generator().manual_seed(11)
            actions = torch.randint(0, 3, (5, n_rooms, room[0]), generator=gen)
            abstract = _episode(EscapeRoomEnv(*room, randomize=True, batch_size=(n_rooms,)), 3, actions)
            ref = None
            for name, opts in settings:
                env = BulletEscapeRoomEnv(*room, randomize=True, batch_size=(n_rooms,), layout=layout, **opts)
                got = _episode(env, 3, actions)
                env.close()
                sync = torch.ones(n_rooms, dtype=torch.bool)
                compared = disturbed_n = changed = bug = 0
                for (g, dist, _), (w, _, _) in zip(got, abstract):
                    same = _same(g, w)
                    compared += int(sync.sum())
                    disturbed_n += int((sync & dist).sum())
                    changed += int((sync & dist & ~same).sum())
                    bug += int((sync & ~dist & ~same).sum())
                    sync &= same
                cells = [f"{compared}", f"{disturbed_n}", f"{changed}", f"{bug}"]
                if ref is None:
                    ref = got
                    cells += ["—", "—", "—", "—"]
                else:
                    sync = torch.ones(n_rooms, dtype=torch.bool)
                    n_cmp = n_same = 0
                    dpos, den, ddist = [], [], []
                    for (g, _, gp), (r, _, rp) in zip(got, ref):
                        same = _same(g, r)
                        n_cmp += int(sync.sum())
                        n_same += int((sync & same).sum())
                        both = sync & same
                        dpos.append((gp[..., :2] - rp[..., :2]).norm(dim=-1)[both].reshape(-1))
                        for key, acc in ((keys.ENERGY, den), (keys.DISTANCE, ddist)):
                            x, y = g.get(key)[both].reshape(-1), r.get(key)[both].reshape(-1)
                            moving = y > 1e-2  # (J or m): robots that moved
                            acc.append(((x - y).abs() / y)[moving])
                        sync = both
                    q = lambda xs: np.quantile(torch.cat(xs).numpy(), [0.5, 0.99])  # noqa: E731
                    p, e, d = q(dpos), q(den), q(ddist)
                    cells += [
                        f"{n_same}/{n_cmp}",
                        f"{p[0]:.3f} / {p[1]:.3f}",
                        f"{100 * e[0]:.0f} % / {100 * e[1]:.0f} %",
                        f"{100 * d[0]:.1f} % / {100 * d[1]:.0f} %",
                    ]
                print(f"| ER({room[0]},{room[1]}) | {layout} | `{name}` | " + " | ".join(cells) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--physics",
        nargs="+",
        default=["v0", "fast"],
        help="settings (PRESET[,option=value...]), the reference first",
    )
    parser.add_argument(
        "--rooms",
        nargs="+",
        default=[(2, 1), (4, 2)],
        type=lambda s: tuple(int(x) for x in s.split(",")),
        help="N,M of each room",
    )
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--episodes", type=int, default=8, help="episodes per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--layout", default="lanes", choices=["lanes", "triangle"], help="of the speed runs")
    parser.add_argument("--accuracy", action="store_true", help="also measure the accuracy of each setting")
    parser.add_argument("--accuracy-rooms", type=int, default=64)
    parser.add_argument("--no-speed", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    settings = [parse_setting(s) for s in args.physics]
    if not args.no_speed:
        speed(args, settings)
    if args.accuracy:
        accuracy(args, settings)


if __name__ == "__main__":
    main()
