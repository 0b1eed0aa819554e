"""``pimbot-rl reproduce | aggregate | evaluate``."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from pimbot_rl.utils import git_commit

QUICK = {"episodes": 1500, "n_seeds": 3}
DEFAULT_SEEDS = 10
#: options of ``reproduce`` whose value is a path: the report shows them as placeholders
PATH_OPTIONS = {"--out": "OUT", "--report-dir": "REPORT_DIR", "--extra-seeds": "EXTRA"}


def _git_commit() -> str:
    commit, dirty = git_commit(short=True)
    if commit is None:
        return "unknown"
    return commit + ("+uncommitted changes" if dirty else "")


def portable_command(argv: Sequence[str] | str, prog: str = "pimbot-rl reproduce") -> str:
    """The command line with every absolute path replaced by a placeholder (``OUT``,
    ``REPORT_DIR``, ``EXTRA``, or ``PATH``), so that a committed report names no path of the
    machine it ran on; relative paths are kept.

    Examples:
        >>> portable_command(["--out", "/work/r", "--report-dir=docs/results", "--seeds", "30"])
        'pimbot-rl reproduce --out OUT --report-dir=docs/results --seeds 30'
    """
    if isinstance(argv, str):
        tokens = shlex.split(argv)
        if tokens[: len(prog.split())] == prog.split():
            tokens = tokens[len(prog.split()) :]
    else:
        tokens = list(argv)

    def place(opt: str | None, value: str) -> str:
        if not (os.path.isabs(value) or value.startswith("~")):
            return value
        return PATH_OPTIONS.get(opt or "", "PATH")

    out, prev = [], None
    for tok in tokens:
        if tok.startswith("--") and "=" in tok:
            opt, _, value = tok.partition("=")
            out.append(f"{opt}={place(opt, value)}")
        elif prev is not None and prev.startswith("--"):
            out.append(place(prev, tok))
        else:
            out.append(place(None, tok))
        prev = tok
    return " ".join([prog, *(shlex.quote(t) for t in out)])


def default_root(quick: bool, algorithm: str, seeds: int) -> Path:
    """``runs/reproduce[-quick][-<algorithm>][-s<seeds>]``: the learner (unless ``lio``) and a
    non-default seed count get their own root, so grids never overwrite each other's runs."""
    name = "reproduce-quick" if quick else "reproduce"
    if algorithm != "lio":
        name += f"-{algorithm}"
    if seeds != (QUICK["n_seeds"] if quick else DEFAULT_SEEDS):
        name += f"-s{seeds}"
    return Path("runs") / name


def _seed_counts(root: Path) -> set[int]:
    """How many seeds the runs already under ``root/runs`` have (their ``seeds`` list, else ``n_seeds``)."""
    import yaml

    found = set()
    for cfg in (root / "runs").glob("*/config.yaml"):
        try:
            c = yaml.safe_load(cfg.read_text()) or {}
        except (OSError, yaml.YAMLError):
            continue
        n = len(c["seeds"]) if isinstance(c.get("seeds"), list) else c.get("n_seeds")
        if isinstance(n, int):
            found.add(n)
    return found


def cmd_reproduce(argv: Sequence[str]) -> None:
    from pimbot_rl.experiments.grid import (
        ALGORITHMS,
        CONDITIONS,
        DEFAULT_ALGORITHM,
        HYDRA_LAUNCHERS,
        LAUNCHERS,
        ROOMS,
        incentive_update_of,
        paper_grid,
        run_grid,
        run_grid_hydra,
    )
    from pimbot_rl.experiments.report import build_report

    p = argparse.ArgumentParser(
        prog="pimbot-rl reproduce",
        description=(
            "Run the PIMbot evaluation grid (rooms x conditions x seeds, plus the defence runs), then write "
            "REPORT.md and figures. Complete runs are reused; interrupted ones resume."
        ),
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"a small version of the same pipeline ({QUICK['n_seeds']} seeds x {QUICK['episodes']} "
        "episodes), clearly labelled as such",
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
        type=int,
        default=None,
        help="parallel jobs (default: one per core; local, joblib and submitit_local)",
    )
    p.add_argument(
        "--launcher",
        choices=LAUNCHERS,
        default="local",
        help="how the jobs run: local (default: subprocesses, one per core), or as one Hydra multirun "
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
        "--rooms", nargs="+", default=list(ROOMS), choices=["er_2_1", "er_3_2", "er_4_2", "er_4_3", "ipd"]
    )
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument(
        "--seeds",
        "--n-seeds",
        dest="seeds",
        type=int,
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
    p.add_argument("--no-defences", action="store_true", help="skip the defence runs")
    p.add_argument("--no-baseline", action="store_true", help="skip the PG baseline run")
    p.add_argument("--report-only", action="store_true", help="only (re)build the report from existing runs")
    p.add_argument("--list", action="store_true", help="print the jobs and exit")
    args = p.parse_args(list(argv))
    episodes = args.episodes or (QUICK["episodes"] if args.quick else 25000)
    seeds = args.seeds or (QUICK["n_seeds"] if args.quick else DEFAULT_SEEDS)
    if episodes < 1 or seeds < 1:
        p.error("--episodes and --seeds must be >= 1")
    for extra in args.extra_seeds:
        if not Path(extra).is_dir():
            p.error(f"--extra-seeds {extra}: not a directory")
    if args.hydra_override and args.launcher == "local":
        p.error("--hydra-override needs --launcher joblib, submitit_local, submitit_slurm or ray")
    if args.ray_address and args.launcher != "ray":
        p.error("--ray-address needs --launcher ray")
    bad = [o for o in args.hydra_override if not o.lstrip("+~").startswith(("hydra.", "hydra/"))]
    if bad:
        p.error(f"--hydra-override takes Hydra settings (hydra.KEY=VALUE or hydra/GROUP=NAME), got {bad}")
    if args.launcher != "local" and not args.report_only and not args.list:
        from pimbot_rl import sweeps

        try:
            sweeps.require_launcher(HYDRA_LAUNCHERS[args.launcher])
        except sweeps.MissingLauncherError as err:
            p.error(str(err))
    root = Path(args.out) if args.out else default_root(args.quick, args.algorithm, seeds)
    other_counts = _seed_counts(root) - {seeds}
    if other_counts and not args.report_only and not args.list:
        p.error(
            f"{root} already holds runs of {', '.join(map(str, sorted(other_counts)))} seeds; a --seeds "
            f"{seeds} grid would overwrite them: give it its own --out (and --extra-seeds to compare the two "
            "in one report)"
        )
    jobs = paper_grid(
        args.rooms,
        args.conditions,
        episodes=episodes,
        n_seeds=seeds,
        defence_room=None if args.no_defences else "er_2_1",
        baseline_room=None if args.no_baseline else "er_2_1",
        algorithm=args.algorithm,
    )
    if args.list:
        for j in jobs:
            print(j.name, " ".join(j.overrides))
        return
    label = "QUICK RUN (not the paper's protocol): " if args.quick else ""
    print(
        f"{label}{len(jobs)} jobs, {seeds} seeds x {episodes} episodes each, algorithm={args.algorithm} -> {root}"
    )
    t0 = time.perf_counter()
    if args.report_only:
        results = []
    elif args.launcher == "local":
        results = run_grid(jobs, root, args.workers)
    else:
        hydra_overrides = list(args.hydra_override)
        if args.ray_address:
            hydra_overrides.insert(0, f"hydra.launcher.address={args.ray_address}")
        results = run_grid_hydra(jobs, root, args.launcher, hydra_overrides, args.workers)
    wall = time.perf_counter() - t0
    failed = [r for r in results if r["status"] not in ("ok", "reused")]
    cmd = portable_command(argv)  # what the report shows; run_info.json keeps the real paths
    if args.quick:
        protocol = (
            f"**QUICK RUN** — {seeds} seeds × {episodes} episodes: a smoke test of the pipeline, "
            "not the paper protocol."
        )
    else:
        protocol = (
            f"Full grid: {seeds} seeds × {episodes} episodes per job, reference hyperparameters, "
            "adversary = agent 0."
        )
    update = incentive_update_of(args.algorithm)
    info_path = root / "run_info.json"
    if results:
        info = {
            "command": "pimbot-rl reproduce " + shlex.join(argv),
            "algorithm": args.algorithm,
            "commit": _git_commit(),
            "launcher": args.launcher,
            "wall_s": round(wall, 1),
            "job_wall_s_sum": round(sum(r.get("wall_s", 0.0) for r in results), 1),
            "n_jobs": len(results),
            "reused": sum(r["status"] == "reused" for r in results),
            "finished_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "cpu_count": os.cpu_count(),
        }
        info_path.parent.mkdir(parents=True, exist_ok=True)
        info_path.write_text(json.dumps(info, indent=2))
    elif info_path.exists():  # --report-only: describe the invocation that produced the runs
        info = json.loads(info_path.read_text())
    else:
        info = None
    if info is not None:
        ran = [
            f"- command: `{portable_command(info['command'])}`",
            f"- code: commit `{info['commit']}`",
            f"- wall time: {info['wall_s'] / 60:.1f} min for {info['n_jobs']} jobs ({info['reused']} reused) on "
            f"{info.get('cpu_count', '?')} cores, finished {info.get('finished_at', '?')}; sum of the jobs' own "
            f"wall times {info['job_wall_s_sum'] / 60:.1f} min",
            f"- launcher: {info.get('launcher', 'local')}",
        ]
        if not results:
            ran.append(f"- report rebuilt by `{cmd}` at commit `{_git_commit()}`")
    else:
        ran = [f"- report built by `{cmd}` at commit `{_git_commit()}` from existing runs"]
    preamble = [
        f"> {protocol}",
        "",
        *ran,
        f"- learner: `--algorithm {args.algorithm}` (`algorithm.incentive_update={update}`); every table "
        "below uses only the runs of this learner",
        "- runs: `OUT/runs/<job>/` (`eval.csv`, `config.yaml`, `status.json`), where OUT is the `--out` of "
        "the command above; every path in this report is relative to OUT",
    ]
    if args.extra_seeds:
        preamble.append(
            "- other seed counts (`--extra-seeds`): "
            + ", ".join(f"`{os.path.relpath(Path(d).resolve(), root.resolve())}`" for d in args.extra_seeds)
            + " (relative to OUT)"
        )
    path, claims, _ = build_report(
        root, args.report_dir, preamble=preamble, learner=update, extra_roots=args.extra_seeds
    )
    if results:
        (Path(args.report_dir) / "jobs.json").write_text(json.dumps(results, indent=2))
    print(f"report: {path}")
    for c in claims:
        print(c.line())
    if failed:
        print(f"{len(failed)} job(s) failed: " + ", ".join(r["job"] for r in failed), file=sys.stderr)
        raise SystemExit(1)


def cmd_aggregate(argv: Sequence[str]) -> None:
    from pimbot_rl.experiments.aggregate import collect, problems, swept_fields, write_table
    from pimbot_rl.experiments.report import build_report, final_per_seed

    p = argparse.ArgumentParser(
        prog="pimbot-rl aggregate",
        description=(
            "Collect every run under SWEEP_DIR into one tidy table (one row per run x evaluation x seed, with "
            "every config field), write the report, and list failed or unfinished runs."
        ),
    )
    p.add_argument("sweep_dir")
    p.add_argument(
        "--out", default=None, help="table path (.parquet or .csv; default SWEEP_DIR/aggregate.csv)"
    )
    p.add_argument("--report-dir", default=None, help="report directory (default SWEEP_DIR/report)")
    p.add_argument(
        "--group-by",
        nargs="*",
        default=None,
        help="config fields to summarise by, e.g. algorithm.lr_actor manipulation.name (default: the "
        "fields whose value differs between the runs; --group-by alone: no summary)",
    )
    p.add_argument("--include-incomplete", action="store_true", help="also keep rows of unfinished runs")
    args = p.parse_args(list(argv))
    root = Path(args.sweep_dir)
    if not root.is_dir():
        p.error(f"{root} is not a directory")
    table, runs = collect(root, include_incomplete=args.include_incomplete)
    out = write_table(table, args.out or root / "aggregate.csv")
    print(
        f"{len(runs)} runs found, {sum(r.status == 'complete' for r in runs)} complete; table: {out} "
        f"({len(table)} rows)"
    )
    for r in problems(runs):
        print(f"  {r.status.upper()}: {r.path} {r.detail}".rstrip())
    group_by = args.group_by
    if group_by is None:  # default: the fields the sweep varied
        group_by = swept_fields([r for r in runs if r.status == "complete"])
    summary: list[str] = []
    if group_by and not table.empty:
        missing = [g for g in group_by if g not in table.columns]
        if missing:
            p.error(
                f"unknown field(s) {missing}; e.g. {', '.join(sorted(c for c in table.columns if '.' in c)[:8])}"
            )
        summary = sweep_summary(table, group_by, final_per_seed)
        print(f"by {', '.join(group_by)} (final = mean of the last evaluations per seed, median over seeds):")
        print("\n".join(summary))
    preamble = []
    if summary:
        preamble = [f"## Sweep summary by {', '.join(f'`{g}`' for g in group_by)}", "", *summary, ""]
    path, _, _ = build_report(
        root,
        args.report_dir or root / "report",
        title=f"pimbot_rl runs under `{root.resolve().name}`",
        preamble=preamble,
    )
    print(f"report: {path}")
    if any(r.status in ("failed", "killed", "stale", "unreadable") for r in runs):
        raise SystemExit(1)


def sweep_summary(table, group_by: Sequence[str], final_per_seed) -> list[str]:
    """Markdown rows: per group, the median over (run, seed) of the final success and return."""
    import pandas as pd

    header = [*group_by, "runs", "seeds", "final success (median)", "collective return (median)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for key, g in table.groupby(list(group_by), dropna=False, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        finals = pd.concat([final_per_seed(rg) for _, rg in g.groupby("run_dir")], ignore_index=True)
        cells = [f"{k:g}" if isinstance(k, float) else str(k) for k in key]
        cells += [
            str(g["run_dir"].nunique()),
            str(len(finals)),
            f"{finals['success_rate'].median():.2f}",
            f"{finals['collective_return'].median():.2f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def cmd_evaluate(argv: Sequence[str]) -> None:
    """Evaluate a trained run's checkpoint, optionally in another env (e.g. the robot room)."""
    import yaml

    from pimbot_rl.envs.games import game_of
    from pimbot_rl.trainers import TrainConfig, Trainer
    from pimbot_rl.trainers.io import CheckpointError, load_checkpoint

    p = argparse.ArgumentParser(
        prog="pimbot-rl evaluate",
        description=(
            "Load RUN_DIR/checkpoint.pt and evaluate its policies (and incentive functions) with epsilon = 0. "
            "Overrides (key=value, Hydra syntax on the run's config) change e.g. env=bullet_er_2_1 for transfer."
        ),
    )
    p.add_argument("run_dir")
    p.add_argument(
        "overrides", nargs="*", help="e.g. env=bullet_er_2_1 env.options.layout=triangle n_eval=20"
    )
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--json", default=None, help="write the per-seed metrics to this file")
    args = p.parse_args(list(argv))
    run_dir = Path(args.run_dir)
    ckpt_path = Path(args.checkpoint) if args.checkpoint else run_dir / "checkpoint.pt"
    try:
        state = load_checkpoint(ckpt_path)
    except CheckpointError as err:
        raise SystemExit(f"pimbot-rl: error: {err}") from None
    cfg_dict = yaml.safe_load((run_dir / "config.yaml").read_text())
    env_overrides = [o for o in args.overrides if o.startswith(("env=", "env.", "+env."))]
    if env_overrides:
        from pimbot_rl.cli import compose_config

        if not any(o.startswith("env=") for o in env_overrides):
            env_overrides.insert(0, f"env={cfg_dict['env']['name']}")
        other = compose_config([*env_overrides, "run_dir=/tmp/unused"]).to_dict()
        reference_env = cfg_dict["env"]
        cfg_dict["env"] = other["env"]
        if (cfg_dict["env"]["n_agents"], game_of(cfg_dict["env"]["kind"])) != (
            reference_env["n_agents"],
            game_of(reference_env["kind"]),
        ):
            raise SystemExit(
                "pimbot-rl: error: env: the target env must have the same agents and game as the "
                f"trained one ({reference_env['name']})"
            )
    for o in args.overrides:
        if o in env_overrides:
            continue
        k, _, v = o.partition("=")
        if k != "n_eval" or not v.isdigit() or int(v) < 1:
            raise SystemExit(
                f"pimbot-rl: error: evaluate accepts env=..., env.<field>=... and n_eval=<positive int>, got {o!r}"
            )
        cfg_dict[k] = int(v)
    cfg_dict.update(run_dir=str(run_dir / "evaluate"), overwrite=True, resume=False, progress=False)
    cfg = TrainConfig.from_dict(cfg_dict)
    trainer = Trainer(cfg)
    try:  # the checks of a resume, for what evaluation needs (same game, agents, networks, seeds)
        trained = trainer.load_weights(state, source=str(ckpt_path))
    except CheckpointError as err:
        raise SystemExit(f"pimbot-rl: error: {err}") from None
    metrics = {k: v.tolist() for k, v in trainer.evaluate().items()}
    print(
        f"{cfg.env.name}: success {sum(metrics['success_rate']) / len(metrics['success_rate']):.2f}, "
        f"collective return {sum(metrics['collective_return']) / len(metrics['collective_return']):.2f} "
        f"(mean over {len(trainer.seeds)} seeds x {cfg.n_eval} episodes; trained {trainer.episode} episodes on "
        f"{trained.env.name})"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"env": cfg.env.name, "metrics": metrics}, indent=2))


COMMANDS = {"reproduce": cmd_reproduce, "aggregate": cmd_aggregate, "evaluate": cmd_evaluate}
