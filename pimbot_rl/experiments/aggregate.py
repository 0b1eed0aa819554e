"""Collect many runs (a reproduce grid, a Hydra multirun, a SLURM sweep) into one tidy table.

Every run directory holds ``config.yaml`` (resolved config), ``status.json`` and ``eval.csv``
(see :mod:`pimbot_rl.trainers.io`). :func:`collect` walks a directory tree, reads every run it
finds, joins each ``eval.csv`` row with the run's config fields (flattened, e.g.
``env.name``, ``manipulation.value``, ``algorithm.lr_actor``) so that any swept field can be
grouped on, and reports the runs that failed, were killed or are unfinished — they are
listed, never silently dropped.

In a Hydra multirun directory every job directory counts, even one where training never
started (only Hydra's ``.hydra/`` is there: the job failed before training, or is still queued);
Hydra's ``.hydra/`` and submitit's ``.submitit/`` folders themselves are never taken for runs.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from pimbot_rl.utils import flatten, pid_alive

#: a "running" run whose status was not refreshed for this long is reported as stale
STALE_AFTER_S = 3600.0


@dataclass
class RunRecord:
    """One run directory as found on disk."""

    path: Path
    status: str
    """complete, running, killed, stale, failed, interrupted, unfinished or unreadable"""
    config: dict[str, Any] = field(default_factory=dict)
    eval: pd.DataFrame | None = None
    detail: str = ""
    episode: int | None = None
    episodes: int | None = None


def _classify(status: dict[str, Any] | None, has_eval: bool) -> tuple[str, str]:
    if status is None:
        return (
            ("unfinished", "no status.json") if has_eval else ("unfinished", "no status.json and no eval.csv")
        )
    s = status.get("status", "unknown")
    if s == "complete":
        episode, episodes = status.get("episode"), status.get("episodes")
        if not isinstance(episode, int) or not isinstance(episodes, int):
            return "unreadable", "status.json says complete but has no episode counts (damaged)"
        if episode < episodes:
            return "unfinished", "status complete but fewer episodes than configured"
        return "complete", ""
    if s == "running":
        host, pid = status.get("host"), status.get("pid")
        if host == socket.gethostname() and isinstance(pid, int) and not pid_alive(pid):
            return "killed", f"process {pid} is gone but the run never finished"
        updated = status.get("updated_at")
        if isinstance(updated, (int, float)) and time.time() - updated > STALE_AFTER_S:
            return "stale", f"no progress reported for {(time.time() - updated) / 60:.0f} min"
        return "running", ""
    if s == "failed":
        return "failed", str(status.get("reason", ""))
    if s == "interrupted":
        return "interrupted", "stopped by a signal; resume=true continues it"
    return "unfinished", f"unknown status {s!r}"


def _seeds(status: dict[str, Any] | None, config: dict[str, Any]) -> list[int] | None:
    """The run's seeds as its status (or else its config) gives them; None if neither does."""
    seeds = (status or {}).get("seeds")
    if (
        isinstance(seeds, list)
        and seeds
        and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        return seeds
    seeds = config.get("seeds")
    if (
        isinstance(seeds, list)
        and seeds
        and all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        return seeds
    seed, n = config.get("seed"), config.get("n_seeds")
    if isinstance(seed, int) and isinstance(n, int) and 0 < n < 10**7:
        return [seed + i for i in range(n)]
    return None


def read_eval(path: str | Path, status: dict[str, Any] | None = None, config: dict[str, Any] | None = None):
    """The verified rows of a run's ``eval.csv`` as a DataFrame (:func:`pimbot_rl.runfiles.read_eval_text`).

    ``status`` and ``config`` are the run's (read from ``path`` when not given). A complete
    run's file must be exactly what its ``status.json`` recorded, and its last evaluation must
    be at its last episode; of an unfinished run, the rows up to the last recorded write.

    Raises:
        RunFileError: naming the file and what is wrong with it.
    """
    import io

    from pimbot_rl.runfiles import EvalRecord, read_eval_text, read_status_file

    path = Path(path)
    if status is None:
        status = read_status_file(path)
    config = config or {}
    complete = bool(status) and status.get("status") == "complete"
    record = EvalRecord.from_dict((status or {}).get("eval_csv"), str(path / "status.json"))
    episode = (status or {}).get("episode")
    text = read_eval_text(
        path / "eval.csv",
        record,
        complete=complete,
        seeds=_seeds(status, config),
        last_episode=episode if complete and isinstance(episode, int) else None,
    )
    return pd.read_csv(io.StringIO(text))


def _has_rows(path: Path) -> bool:
    try:
        return path.read_bytes().count(b"\n") > 1
    except OSError:
        return True


def read_run(path: str | Path) -> RunRecord:
    """Read one run directory; never raises for a broken run (its status says what is wrong).

    Damage is never a silent result: a ``status.json`` or ``config.yaml`` that cannot be read
    or holds no mapping, and an ``eval.csv`` that is not what the run recorded (:func:`read_eval`),
    make the run ``unreadable``, with the file and the problem in ``detail``.
    """
    from pimbot_rl.runfiles import RunFileError, read_status_file

    path = Path(path)
    try:
        status = read_status_file(path)
    except RunFileError as err:
        return RunRecord(path, "unreadable", detail=str(err))
    config: dict[str, Any] = {}
    try:
        loaded = yaml.safe_load((path / "config.yaml").read_text(encoding="utf-8"))
    except FileNotFoundError:
        loaded = {}
    except (yaml.YAMLError, OSError, UnicodeDecodeError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        return RunRecord(path, "unreadable", detail=f"{path / 'config.yaml'} is damaged ({reason})")
    if loaded is not None and not isinstance(loaded, dict):
        return RunRecord(
            path,
            "unreadable",
            detail=f"{path / 'config.yaml'} is damaged (it holds a {type(loaded).__name__})",
        )
    config = loaded or {}
    df = None
    has_file = (path / "eval.csv").exists()
    if not config and (status is not None or (has_file and _has_rows(path / "eval.csv"))):
        what = (
            "status.json and eval.csv"
            if status is not None and has_file
            else ("status.json" if status is not None else "eval.csv")
        )
        return RunRecord(
            path,
            "unreadable",
            detail=f"{path / 'config.yaml'} is missing or empty: the configuration of its {what} is unknown",
        )
    if has_file or (status or {}).get("status") == "complete" or (status or {}).get("eval_csv"):
        try:
            df = read_eval(path, status, config)
        except RunFileError as err:
            return RunRecord(path, "unreadable", config=config, detail=str(err))
        except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as err:
            return RunRecord(path, "unreadable", config=config, detail=f"{path / 'eval.csv'}: {err}")
    state, detail = _classify(status, df is not None)
    if status is None and df is None and not config and (path / ".hydra").is_dir():
        detail = (
            "Hydra job without a run: it failed before training started or has not started yet "
            "(see .hydra/overrides.yaml and the job's log)"
        )
    episode = None if status is None else status.get("episode")
    episodes = None if status is None else status.get("episodes")
    return RunRecord(
        path,
        state,
        config,
        df,
        detail,
        episode if isinstance(episode, int) else None,
        episodes if isinstance(episodes, int) else None,
    )


def find_run_dirs(root: str | Path) -> list[Path]:
    """Every directory under ``root`` (itself included) that looks like a run.

    A run has ``status.json``, ``config.yaml`` or ``eval.csv``; a Hydra job directory (one with
    ``.hydra/``) is a run too, even before training wrote anything. Files inside hidden folders
    below ``root`` (``.hydra/``, ``.submitit/``, ...) are never runs.
    """
    root = Path(root)
    found = set()
    for marker in ("status.json", "config.yaml", "eval.csv", ".hydra"):
        for p in root.rglob(marker):
            rel = p.relative_to(root).parts[:-1]
            if any(part.startswith(".") for part in rel):
                continue
            if marker == ".hydra" and not p.is_dir():
                continue
            found.add(p.parent)
    return sorted(found)


def swept_fields(runs: list[RunRecord]) -> list[str]:
    """The config fields (flattened) that tell the runs apart, e.g. ``["algorithm.lr_actor"]``.

    Of the fields whose value differs between the runs, only those that split the runs into
    more groups are kept, preferring short names and ``*.name`` (``env.name``, not also the
    ``env.n_agents`` that comes with it). Fields that do not change what a run computes
    (``run_dir``, ``progress``, ...) and the seeds are left out: a group summarises over them.
    """
    ignore = {"run_dir", "progress", "resume", "overwrite", "threads", "logger", "seed", "seeds"}
    flat = [
        {k: json.dumps(v, sort_keys=True, default=str) for k, v in flatten(r.config).items()}
        for r in runs
        if r.config
    ]
    keys = {k for f in flat for k in f if k not in ignore}
    varying = [k for k in keys if len({f.get(k) for f in flat}) > 1]
    chosen: list[str] = []
    groups = 1
    for key in sorted(varying, key=lambda k: (k.count("."), not k.endswith(".name"), k)):
        n = len({tuple(f.get(c) for c in [*chosen, key]) for f in flat})
        if n > groups:
            chosen.append(key)
            groups = n
    return chosen


def collect(root: str | Path, include_incomplete: bool = False) -> tuple[pd.DataFrame, list[RunRecord]]:
    """Tidy table of all runs under ``root`` and the list of every run found.

    Args:
        root: a directory tree of runs.
        include_incomplete: also keep the eval rows of runs that did not complete.

    Returns:
        ``(table, runs)``: one row per (run, evaluation episode, seed) with the eval columns,
        ``run_dir``, ``status`` and every flattened config field; ``runs`` lists every run
        directory with its status (failed/killed/unfinished ones included).
    """
    runs = [read_run(p) for p in find_run_dirs(root)]
    frames = []
    for r in runs:
        if r.eval is None or (r.status != "complete" and not include_incomplete):
            continue
        df = r.eval.copy()
        meta = {k: v for k, v in flatten(r.config).items() if k not in df.columns}
        for k, v in meta.items():
            df[k] = v
        df["run_dir"] = str(r.path)
        df["status"] = r.status
        frames.append(df)
    table = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    return table, runs


def write_table(table: pd.DataFrame, path: str | Path) -> Path:
    """Write the tidy table as parquet when ``path`` ends with .parquet (and pyarrow exists), else CSV."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".parquet":
        try:
            table.to_parquet(path, index=False)
            return path
        except ImportError:
            path = path.with_suffix(".csv")
    table.to_csv(path, index=False)
    return path


def problems(runs: list[RunRecord]) -> list[RunRecord]:
    """The runs that are not complete (failed, killed, stale, interrupted, unfinished, unreadable)."""
    return [r for r in runs if r.status != "complete"]


def sweep_summary(table: pd.DataFrame, group_by: Sequence[str], final_per_seed) -> list[str]:
    """Markdown rows: per group, the median over (run, seed) of the final success and return.

    ``final_per_seed`` maps one run's rows to its final metrics per seed
    (:func:`pimbot_rl.experiments.report.cells.final_per_seed`, which reads this module's tables).
    """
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
