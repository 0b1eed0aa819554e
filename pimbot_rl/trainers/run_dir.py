"""What a run does with its directory: start a new run, resume one, replace one, or refuse.

* A directory that holds a run (``eval.csv``, ``checkpoint.pt`` or ``status.json``) is never
  touched unless ``resume=true`` (continue it) or ``overwrite=true`` (delete those files and
  the loggers' files first); otherwise :class:`~pimbot_rl.trainers.errors.RunDirExistsError`.
* ``resume=true`` continues from ``checkpoint.pt``. ``eval.csv`` must still hold what the
  checkpoint recorded (:class:`~pimbot_rl.runfiles.EvalCSV`); rows past it are recomputed, and
  the CSV logger's files are cut back to the checkpoint's episode too. Without a checkpoint it
  starts afresh, which rewrites ``eval.csv``: allowed only if ``config.yaml`` says that file
  came from the same learning problem (its rows are then recomputed identically), never over
  the results of another one, nor over results whose configuration is unknown.
* Every check comes before the first write: a refused command leaves the directory as it was.
* The directory is locked while a run trains (:func:`locked`), so a second trainer never
  writes into, or deletes, a run that is still going.
* A pack's checkpoints (:mod:`~pimbot_rl.trainers.packed`) are written in two phases: every
  job's ``checkpoint.pending.pt`` first, then each renamed over its ``checkpoint.pt``.
  :func:`settle_pending_checkpoints` finishes or undoes a pack's checkpoint that a kill
  interrupted, so the jobs of a pack always resume from one episode.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml

from pimbot_rl.config.schema import TrainConfig
from pimbot_rl.trainers import io as rio
from pimbot_rl.trainers.errors import RunDirExistsError

log = logging.getLogger("pimbot_rl")

#: the files whose presence means that a directory holds a run
RUN_FILES = ("eval.csv", "checkpoint.pt", "status.json")

#: a pack's checkpoint of this job, written but not yet committed (:func:`settle_pending_checkpoints`)
PENDING_CHECKPOINT = "checkpoint.pending.pt"

#: what the loggers write into a run directory (TorchRL's CSV logger, wandb's offline runs)
LOGGER_DIRS = ("logs", "wandb")


@contextmanager
def locked(run_dir: Path) -> Iterator[None]:
    """Hold ``run_dir``'s :class:`~pimbot_rl.trainers.io.RunLock`; a live holder is a ``RunDirExistsError``."""
    try:
        lock = rio.RunLock(run_dir).acquire()
    except rio.RunLockedError as err:
        raise RunDirExistsError(str(err)) from None
    try:
        yield
    finally:
        lock.release()


def open_run(
    run_dir: Path,
    cfg: TrainConfig,
    columns: Sequence[str],
    resume_from: Callable[[dict[str, Any], str], int],
) -> rio.EvalCSV:
    """Make ``run_dir`` ready for ``cfg``'s run (new, resumed or replaced) and open its ``eval.csv``.

    ``resume_from(state, source)`` restores the trainer from a loaded checkpoint and returns
    its episode; ``eval.csv`` then keeps exactly the rows the checkpoint recorded. Writes
    ``config.yaml`` and ``meta.json`` (provenance). Call it while holding :func:`locked`.

    Raises:
        RunDirExistsError: the directory holds a run that may not be resumed or replaced.
        CheckpointError: the checkpoint to resume is damaged or from another configuration.
        EvalFileError: ``eval.csv`` lost or changed rows the checkpoint recorded.
    """
    # we hold the run's lock: temp files are leftovers of a killed writer
    if run_dir.is_dir():
        rio.remove_stale_temp_files(run_dir)
    existing = [p for p in RUN_FILES if (run_dir / p).exists()]
    if existing and not cfg.resume:
        if not cfg.overwrite:
            raise RunDirExistsError(
                f"run_dir {run_dir} already holds a run ({', '.join(existing)}); pass "
                "resume=true to continue it, overwrite=true to replace it, or another run_dir"
            )
        for p in (*existing, PENDING_CHECKPOINT):
            (run_dir / p).unlink(missing_ok=True)
        clear_logger_files(run_dir)
    ckpt = run_dir / "checkpoint.pt"
    resume_episode, record = None, None
    if cfg.resume and ckpt.exists():
        state = rio.load_checkpoint(ckpt)
        resume_episode = resume_from(state, str(ckpt))
        record = state.get("eval_csv")
    elif cfg.resume:
        _check_fresh_start_allowed(run_dir, cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    csv = rio.EvalCSV(run_dir / "eval.csv", columns, resume_episode, record, seeds=cfg.seed_list)
    if resume_episode is not None:
        truncate_logger_files(run_dir, resume_episode)
        log.info("resumed %s at episode %d", run_dir, resume_episode)
    elif cfg.resume:
        clear_logger_files(run_dir)
        log.info("resume requested but %s has no checkpoint: starting fresh", run_dir)
    rio.atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    rio.atomic_write_text(run_dir / "meta.json", json.dumps(rio.run_metadata(cfg.seed_list), indent=2) + "\n")
    return csv


def _check_fresh_start_allowed(run_dir: Path, cfg: TrainConfig) -> None:
    """Refuse to start afresh over an ``eval.csv`` of another, or of an unknown, configuration."""
    saved_cfg = run_dir / "config.yaml"
    csv_path = run_dir / "eval.csv"
    try:
        rows = csv_path.read_bytes().count(b"\n") - 1 if csv_path.exists() else -1
    except OSError:
        rows = 1  # unreadable: it may hold results
    if rows <= 0:
        return  # nothing (or only a header) to lose
    if not saved_cfg.exists():
        raise RunDirExistsError(
            f"run_dir {run_dir} has no checkpoint to resume and no config.yaml, and its eval.csv "
            f"holds {rows} rows of an unknown configuration; pass overwrite=true to replace it, "
            "or another run_dir"
        )
    try:
        saved = TrainConfig.from_dict(yaml.safe_load(saved_cfg.read_text(encoding="utf-8")) or {})
        same = not cfg.learning_differences(saved)
    except (yaml.YAMLError, ValueError, TypeError, OSError):
        same = False
    if not same:
        raise RunDirExistsError(
            f"run_dir {run_dir} has no checkpoint to resume, and its eval.csv was written by "
            "a different configuration; pass overwrite=true to replace it, or another run_dir"
        )


def clear_logger_files(run_dir: Path) -> None:
    """Delete what the loggers wrote into ``run_dir`` (:data:`LOGGER_DIRS`): a new run starts them anew."""
    for name in LOGGER_DIRS:
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def truncate_logger_files(run_dir: Path, episode: int) -> None:
    """Cut the CSV logger's scalar files (``step,value`` lines) back to the steps up to ``episode``.

    A resumed run logs the episodes after its checkpoint again; without this they would be in
    the files twice. A torn last line goes too.
    """
    logs = run_dir / "logs"
    if not logs.is_dir():
        return
    for path in logs.rglob("*.csv"):
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            path.unlink(missing_ok=True)  # damaged: a logger file is a view, eval.csv is the record
            continue
        lines = text.split("\n")
        whole = lines if text.endswith("\n") else lines[:-1]
        kept = []
        for line in whole:
            step, sep, _ = line.partition(",")
            try:
                if sep and int(step) <= episode:
                    kept.append(line)
            except ValueError:
                continue
        new = "".join(f"{line}\n" for line in kept)
        if new != text:
            rio.atomic_write_text(path, new)


def settle_pending_checkpoints(run_dirs: Sequence[Path]) -> str | None:
    """Finish or undo a pack's checkpoint that a kill interrupted, for the jobs in ``run_dirs``.

    A pack writes every job's :data:`PENDING_CHECKPOINT`, then renames each over its
    ``checkpoint.pt``. If every job of ``run_dirs`` has the newest pending episode (pending or
    already renamed), the renames are finished; otherwise the pending files are deleted and every
    job keeps its ``checkpoint.pt``. Either way the jobs resume from one episode, and each job's
    checkpoint is a state of its own run (so either is a valid resume, alone or packed). A
    pending file that cannot be read is deleted. Call it holding every directory's lock.

    Returns what was done (for the log), or ``None`` if there was nothing to settle.
    """
    pending = {d: d / PENDING_CHECKPOINT for d in map(Path, run_dirs) if (d / PENDING_CHECKPOINT).exists()}
    if not pending:
        return None

    def episode(path: Path) -> int | None:
        try:
            return int(rio.load_checkpoint(path)["episode"])
        except (rio.CheckpointError, KeyError, TypeError, ValueError):
            return None

    pend = {d: episode(p) for d, p in pending.items()}
    newest = max((e for e in pend.values() if e is not None), default=None)
    have = [pend.get(d) == newest or episode(d / "checkpoint.pt") == newest for d in map(Path, run_dirs)]
    commit = newest is not None and all(have)
    for d, p in pending.items():
        if commit and pend[d] == newest:
            os.replace(p, d / "checkpoint.pt")
        else:
            p.unlink(missing_ok=True)
        rio.fsync_dir(d)
    if commit:
        return f"finished the pack's checkpoint at episode {newest} ({len(pending)} job(s) were pending)"
    return f"undid an unfinished pack checkpoint (episode {newest}) in {len(pending)} job(s)"
