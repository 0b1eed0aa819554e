"""``pimbot-rl reproduce``: the options of :func:`pimbot_rl.experiments.reproduce.reproduce`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pimbot_rl.experiments.reproduce import (
    DEFAULT_SEEDS,
    PAPER_EPISODES,
    QUICK,
    default_root,
    reproduce,
    seed_counts,
)
from pimbot_rl.utils import one_line_errors


def _bounded(low: int, high: int, what: str):
    """An argparse type: an int in [low, high], else an error that says why."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be in [{low}, {high}] ({what}), got {value}")
        return value

    return parse


def _parser() -> argparse.ArgumentParser:
    from pimbot_rl.experiments.grid import ALGORITHMS, CONDITIONS, DEFAULT_ALGORITHM, LAUNCHERS, ROOMS

    p = argparse.ArgumentParser(
        prog="pimbot-rl reproduce",
        description=(
            "Run the PIMbot evaluation grid (rooms x conditions x seeds, plus the defence runs), then write "
            "REPORT.md and figures. Complete runs are reused; interrupted ones resume."
        ),
    )
    one_line_errors(p, "reproduce")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"the first run (make run): {' and '.join(QUICK['rooms'])} under LIO, PG, the four manipulations "
        f"and {', '.join(QUICK['defences'])} at {QUICK['n_seeds']} seeds x {QUICK['episodes']} episodes "
        "(about 5 min on 2 cores), clearly labelled; the claims its runs are too short for are listed as "
        "not checked here",
    )
    p.add_argument(
        "--out",
        default=None,
        help="root of the runs (default runs/reproduce, runs/reproduce-quick; with --algorithm other than lio "
        "or a non-default --seeds the name gets -ALGORITHM and -sSEEDS, e.g. runs/reproduce-lio_reference-s30). "
        "Use one root per seed count: a grid with other --seeds would overwrite the runs",
    )
    p.add_argument("--report-dir", default="report", help="where REPORT.md and figures/ go (default: report)")
    p.add_argument(
        "--workers",
        type=_bounded(1, 1024, "processes at once"),
        default=None,
        help="parallel processes (default: one per core; packed, local, joblib and submitit_local)",
    )
    p.add_argument(
        "--launcher",
        choices=LAUNCHERS,
        default="packed",
        help="how the jobs run: packed (default: the jobs of one room and learner train as one batch, "
        "one process per pack, one per core), local (one subprocess per job), or as one Hydra multirun "
        "through a launcher plugin (pip install 'pimbot-rl[sweeps]'): joblib (local processes), "
        "submitit_local (submitit on this machine), submitit_slurm (a SLURM array, "
        "hydra/launcher=slurm), ray (one Ray task per job on a Ray cluster, pip install 'pimbot-rl[ray]'; "
        "see docs/SWEEPS.md)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="with --launcher ray: the cluster's head (HOST:PORT of `ray start --head`, or auto for one "
        "started on this machine); default $RAY_ADDRESS, else a one-machine Ray",
    )
    p.add_argument(
        "--hydra-override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a Hydra override for the launcher, repeatable, e.g. hydra.launcher.partition=gpu "
        "hydra.launcher.timeout_min=240 (needs --launcher other than local)",
    )
    p.add_argument(
        "--rooms",
        nargs="+",
        default=None,
        choices=["er_2_1", "er_3_2", "er_4_2", "er_4_3", "ipd"],
        help=f"the rooms (default {' '.join(ROOMS)}; with --quick {' '.join(QUICK['rooms'])})",
    )
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    p.add_argument("--episodes", type=_bounded(1, 2**32, "training episodes per seed"), default=None)
    p.add_argument(
        "--seeds",
        "--n-seeds",
        dest="seeds",
        type=_bounded(1, 10**6, "seeds per job"),
        default=None,
        help=f"seeds per job (default {DEFAULT_SEEDS}), e.g. --seeds 30",
    )
    p.add_argument(
        "--algorithm",
        choices=ALGORITHMS,
        default=DEFAULT_ALGORITHM,
        help=f"the LIO learner of every LIO run (default {DEFAULT_ALGORITHM}): lio (the paper's per-giver "
        "incentive update) or lio_reference (the reference code's coupled update, "
        "configs/algorithm/lio_reference.yaml). Job names of learners other than lio end with "
        "__ALGORITHM; the report uses only this learner's runs and says so",
    )
    p.add_argument(
        "--extra-seeds",
        action="append",
        default=[],
        metavar="DIR",
        help="the --out of a grid run with another --seeds (repeatable): the report shows its verdicts "
        "next to this grid's for the claims that are close, e.g. "
        "reproduce --report-only --out runs/reproduce --extra-seeds runs/reproduce-s30",
    )
    p.add_argument(
        "--adaptive",
        action="store_true",
        help="add the learned (adaptive) attacks of docs/SCIENCE.md §4c: learned_incentive and learned_policy "
        "(harm_team) and random incentives in [0, R_max] in every room of --rooms, and on ER(2,1) (unless "
        "--no-defences) both learned attacks under every defence and clean LIO under outcome_trust",
    )
    p.add_argument("--no-defences", action="store_true", help="skip the defence runs")
    p.add_argument("--no-baseline", action="store_true", help="skip the PG baseline run")
    p.add_argument("--report-only", action="store_true", help="only (re)build the report from existing runs")
    p.add_argument(
        "--robots",
        action="store_true",
        help="also evaluate every trained Escape Room cell (ER(2,1), ER(4,2), ER(4,3)) in its robot room, "
        "lanes and triangle layouts, 20 episodes per seed, next to the abstract room, and add the section "
        "(table, energy figure, one GIF per ER(2,1) condition) to the report; with --report-only it "
        "evaluates an existing grid without training",
    )
    p.add_argument(
        "--robots-dir",
        default=None,
        metavar="DIR",
        help="where the robot-room evaluations are cached, one JSON per cell and layout, reused while the "
        "checkpoint is the same (default OUT/robots)",
    )
    p.add_argument(
        "--robots-physics",
        default=None,
        metavar="PRESET",
        help="the robot rooms' physics preset for --robots (env.options.physics: fast, the default, v0, lite "
        "or planar; docs/results/ROBOTS.md compares them); cached evaluations of another preset are redone",
    )
    p.add_argument("--list", action="store_true", help="print the jobs and exit")
    return p


def cmd_reproduce(argv: Sequence[str]) -> None:
    """``pimbot-rl reproduce``: run (or resume) the paper's grid, then write the report."""
    from pimbot_rl.experiments.grid import (
        HYDRA_LAUNCHERS,
        LOCAL_LAUNCHERS,
        ROOMS,
        adaptive_grid,
        merge_jobs,
        paper_grid,
    )

    p = _parser()
    args = p.parse_args(list(argv))
    episodes = (
        args.episodes if args.episodes is not None else (QUICK["episodes"] if args.quick else PAPER_EPISODES)
    )
    seeds = args.seeds if args.seeds is not None else (QUICK["n_seeds"] if args.quick else DEFAULT_SEEDS)
    if episodes < 1 or seeds < 1:
        p.error("--episodes and --seeds must be >= 1")
    for extra in args.extra_seeds:
        if not Path(extra).is_dir():
            p.error(f"--extra-seeds {extra}: not a directory")
    if args.hydra_override and args.launcher in LOCAL_LAUNCHERS:
        p.error("--hydra-override needs --launcher joblib, submitit_local, submitit_slurm or ray")
    if args.ray_address and args.launcher != "ray":
        p.error("--ray-address needs --launcher ray")
    bad = [o for o in args.hydra_override if not o.lstrip("+~").startswith(("hydra.", "hydra/"))]
    if bad:
        p.error(f"--hydra-override takes Hydra settings (hydra.KEY=VALUE or hydra/GROUP=NAME), got {bad}")
    if args.robots_physics is not None:
        if not args.robots:
            p.error("--robots-physics needs --robots")
        from pimbot_rl.envs.bullet.core import PHYSICS_PRESETS

        if args.robots_physics not in PHYSICS_PRESETS:
            p.error(f"--robots-physics must be one of {sorted(PHYSICS_PRESETS)}, got {args.robots_physics!r}")
    if args.launcher not in LOCAL_LAUNCHERS and not args.report_only and not args.list:
        from pimbot_rl.experiments.launch import MissingLauncherError, require_launcher

        try:
            require_launcher(HYDRA_LAUNCHERS[args.launcher])
        except MissingLauncherError as err:
            p.error(str(err))
    root = Path(args.out) if args.out else default_root(args.quick, args.algorithm, seeds)
    other_counts = seed_counts(root) - {seeds}
    if other_counts and not args.report_only and not args.list:
        p.error(
            f"{root} already holds runs of {', '.join(map(str, sorted(other_counts)))} seeds; a --seeds "
            f"{seeds} grid would overwrite them: give it its own --out (and --extra-seeds to compare the two "
            "in one report)"
        )
    if args.rooms is None:
        args.rooms = list(QUICK["rooms"] if args.quick else ROOMS)
    defence_kw = (
        {"defences": QUICK["defences"], "defence_attacks": QUICK["defence_attacks"]} if args.quick else {}
    )
    jobs = paper_grid(
        args.rooms,
        args.conditions,
        episodes=episodes,
        n_seeds=seeds,
        defence_room=None if args.no_defences else "er_2_1",
        baseline_room=None if args.no_baseline else "er_2_1",
        algorithm=args.algorithm,
        **defence_kw,
    )
    if args.adaptive:
        adaptive = adaptive_grid(
            args.rooms,
            episodes=episodes,
            n_seeds=seeds,
            defence_room=None if args.no_defences else "er_2_1",
            algorithm=args.algorithm,
        )
        jobs = merge_jobs(jobs, adaptive)
    if args.list:
        for j in jobs:
            print(j.name, " ".join(j.overrides))
        return
    label = "QUICK RUN (not the paper's protocol): " if args.quick else ""
    print(
        f"{label}{len(jobs)} jobs, {seeds} seeds x {episodes} episodes each, algorithm={args.algorithm} -> {root}"
    )
    path, claims, failed = reproduce(
        jobs,
        root,
        argv,
        quick=args.quick,
        episodes=episodes,
        seeds=seeds,
        algorithm=args.algorithm,
        launcher=args.launcher,
        workers=args.workers,
        hydra_overrides=args.hydra_override,
        ray_address=args.ray_address,
        report_dir=args.report_dir,
        extra_seeds=args.extra_seeds,
        report_only=args.report_only,
        robots=args.robots,
        robots_dir=args.robots_dir,
        robots_physics=args.robots_physics,
    )
    print(f"report: {path}")
    from pimbot_rl.experiments.report.claims import without_missing

    shown, note = without_missing(claims) if args.quick else (claims, None)
    for c in shown:
        print(c.line())
    if note:
        print(note)
    if failed:
        print(f"{len(failed)} job(s) failed: " + ", ".join(r["job"] for r in failed), file=sys.stderr)
        raise SystemExit(1)
