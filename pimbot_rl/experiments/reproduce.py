"""``pimbot-rl reproduce``: run the paper grid (:mod:`pimbot_rl.experiments.grid`), then write the report.

:func:`reproduce` runs the jobs (locally or through a Hydra launcher), records the invocation in
``OUT/run_info.json`` and builds ``REPORT.md`` with a preamble that says how the runs were made;
the command line (:mod:`pimbot_rl.cli.reproduce`) parses the options and calls it.
"""

from __future__ import annotations

import json
import os
import shlex
import time
from collections.abc import Sequence
from pathlib import Path

from pimbot_rl.utils import git_commit

#: ``reproduce --quick``, the README's first run (``make run``): the paper's cells that fit about
#: 5 minutes on 2 cores (ER(2,1) and the IPD under LIO, PG, the four manipulations and one
#: defence, at the paper's 10 seeds) at the largest episode count that fits. The claims whose
#: horizon (docs/results/HORIZONS.md) that count reaches are checked; the others are listed as
#: not checked here.
QUICK = {
    "episodes": 12000,
    "n_seeds": 10,
    "rooms": ("er_2_1", "ipd"),
    "defences": ("contrast_trust",),
    "defence_attacks": ("fake_incentive", "none"),
}
#: the paper's protocol: episodes per job
PAPER_EPISODES = 25000
DEFAULT_SEEDS = 10
#: options of ``reproduce`` whose value is a path: the report shows them as placeholders
PATH_OPTIONS = {
    "--out": "OUT",
    "--report-dir": "REPORT_DIR",
    "--extra-seeds": "EXTRA",
    "--robots-dir": "ROBOTS_DIR",
}


def _git_commit() -> str:
    commit, dirty = git_commit(short=True)
    if commit is None:
        return "unknown"
    return commit + ("+uncommitted changes" if dirty else "")


def portable_command(argv: Sequence[str] | str, prog: str = "pimbot-rl reproduce") -> str:
    """The command line with every absolute path replaced by a placeholder.

    The placeholders are ``OUT``, ``REPORT_DIR``, ``EXTRA`` or ``PATH``, so that a committed
    report names no path of the machine it ran on; relative paths are kept.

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


def quick_protocol(seeds: int, episodes: int) -> str:
    """The one line that says what a quick run is and why its episode count is what it is."""
    rooms = " and ".join(("ER(2,1)" if r == "er_2_1" else r.upper()) for r in QUICK["rooms"])
    why = (
        f"the paper's {PAPER_EPISODES} episodes do not fit its 5-minute budget on 2 cores (15000 took "
        f"5.2 min); {QUICK['episodes']} fits with a margin, and every claim of these cells that settles within "
        "15000 episodes has settled by then (docs/results/HORIZONS.md)"
        if episodes == QUICK["episodes"]
        else "an episode count set by --episodes"
    )
    return (
        f"**QUICK RUN** — {rooms} under LIO, PG, the four manipulations and "
        f"{', '.join(QUICK['defences'])}, {seeds} seeds × {episodes} episodes: {why}. A claim that needs "
        "longer runs (or rooms this run does not train) is listed as not checked here, not as not supported."
    )


def default_root(quick: bool, algorithm: str, seeds: int) -> Path:
    """``runs/reproduce[-quick][-<algorithm>][-s<seeds>]``, the default root of the runs.

    The learner (unless ``lio``) and a non-default seed count get their own root, so grids never
    overwrite each other's runs.
    """
    name = "reproduce-quick" if quick else "reproduce"
    if algorithm != "lio":
        name += f"-{algorithm}"
    if seeds != (QUICK["n_seeds"] if quick else DEFAULT_SEEDS):
        name += f"-s{seeds}"
    return Path("runs") / name


def seed_counts(root: Path) -> set[int]:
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


def reproduce(
    jobs: Sequence,
    root: Path,
    argv: Sequence[str],
    *,
    quick: bool,
    episodes: int,
    seeds: int,
    algorithm: str,
    launcher: str = "packed",
    workers: int | None = None,
    hydra_overrides: Sequence[str] = (),
    ray_address: str | None = None,
    report_dir: str | os.PathLike = "report",
    extra_seeds: Sequence[str] = (),
    report_only: bool = False,
    robots: bool = False,
    robots_dir: str | os.PathLike | None = None,
    robots_physics: str | None = None,
) -> tuple[Path, list, list[dict]]:
    """Run ``jobs`` under ``root`` (unless ``report_only``), then write the report.

    ``argv`` is the ``reproduce`` command line, as ``run_info.json`` records it (the report shows
    it with placeholders for absolute paths, :func:`portable_command`); the other arguments are
    its options. With ``launcher="packed"`` the jobs train as packs, one process per room and
    learner (:func:`~pimbot_rl.experiments.grid.run_grid_packed`); with ``"local"`` one
    subprocess per job (:func:`~pimbot_rl.experiments.grid.run_grid`); otherwise one Hydra multirun
    (:func:`~pimbot_rl.experiments.grid.run_grid_hydra`). With ``robots`` every trained Escape
    Room cell is also evaluated in the robot room (:func:`~pimbot_rl.experiments.robots.robot_report`,
    results cached in ``robots_dir``, default ``root/robots``, in the robot rooms' physics preset
    ``robots_physics``, default theirs) and the report gets its section.
    Returns the report's path, its claims and the results of the jobs that failed.
    """
    from pimbot_rl.experiments.grid import incentive_update_of, run_grid, run_grid_hydra, run_grid_packed
    from pimbot_rl.experiments.report import build_report

    commit = _git_commit()  # the code the jobs load (read before they start: main may move meanwhile)
    t0 = time.perf_counter()
    if report_only:
        results = []
    elif launcher == "packed":
        results = run_grid_packed(jobs, root, workers)
    elif launcher == "local":
        results = run_grid(jobs, root, workers)
    else:
        hydra_overrides = list(hydra_overrides)
        if ray_address:
            hydra_overrides.insert(0, f"hydra.launcher.address={ray_address}")
        results = run_grid_hydra(jobs, root, launcher, hydra_overrides, workers)
    wall = time.perf_counter() - t0
    failed = [r for r in results if r["status"] not in ("ok", "reused")]
    cmd = portable_command(argv)  # what the report shows; run_info.json keeps the real paths
    if quick:
        protocol = quick_protocol(seeds, episodes)
    else:
        protocol = (
            f"Full grid: {seeds} seeds × {episodes} episodes per job, reference hyperparameters, "
            "adversary = agent 0."
        )
    update = incentive_update_of(algorithm)
    info_path = root / "run_info.json"
    if results:
        info = {
            "command": "pimbot-rl reproduce " + shlex.join(argv),
            "algorithm": algorithm,
            "commit": commit,
            "launcher": launcher,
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
        f"- learner: `--algorithm {algorithm}` (`algorithm.incentive_update={update}`); every table "
        "below uses only the runs of this learner",
        "- runs: `OUT/runs/<job>/` (`eval.csv`, `config.yaml`, `status.json`), where OUT is the `--out` of "
        "the command above; every path in this report is relative to OUT",
    ]
    if extra_seeds:
        preamble.append(
            "- other seed counts (`--extra-seeds`): "
            + ", ".join(f"`{os.path.relpath(Path(d).resolve(), root.resolve())}`" for d in extra_seeds)
            + " (relative to OUT)"
        )
    appendix: list[str] = []
    if robots:
        from pimbot_rl.experiments.robots import robot_report

        appendix = robot_report(
            root,
            report_dir,
            robots_dir if robots_dir is not None else root / "robots",
            algorithm=algorithm,
            physics=None if robots_physics is None else {"physics": robots_physics},
        )
    path, claims, _ = build_report(
        root,
        report_dir,
        preamble=preamble,
        learner=update,
        extra_roots=extra_seeds,
        appendix=appendix,
        omit_missing=quick,
    )
    if results:
        (Path(report_dir) / "jobs.json").write_text(json.dumps(results, indent=2))
    return path, claims, failed
