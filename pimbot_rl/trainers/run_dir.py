"""What a run does with its directory: start a new run, resume one, replace one, or refuse.

* A directory that holds a run (``eval.csv``, ``checkpoint.pt`` or ``status.json``) is never
  touched unless ``resume=true`` (continue it) or ``overwrite=true`` (delete those files
  first); otherwise :class:`~pimbot_rl.trainers.errors.RunDirExistsError`.
* ``resume=true`` continues from ``checkpoint.pt``. Without a checkpoint it starts afresh,
  which rewrites ``eval.csv``: allowed only if that file came from the same learning problem
  (its rows are then recomputed identically), never over the results of another one.
* The directory is locked while a run trains (:func:`locked`), so a second trainer never
  writes into, or deletes, a run that is still going.
"""

from __future__ import annotations

import json
import logging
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
    its episode; ``eval.csv`` then keeps the rows up to that episode. Writes ``config.yaml``
    and ``meta.json`` (provenance). Call it while holding :func:`locked`.

    Raises:
        RunDirExistsError: the directory holds a run that may not be resumed or replaced.
        CheckpointError: the checkpoint to resume is damaged or from another configuration.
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
        for p in existing:
            (run_dir / p).unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt = run_dir / "checkpoint.pt"
    resume_episode = None
    if cfg.resume and ckpt.exists():
        resume_episode = resume_from(rio.load_checkpoint(ckpt), str(ckpt))
        log.info("resumed %s at episode %d", run_dir, resume_episode)
    elif cfg.resume:
        _check_fresh_start_allowed(run_dir, cfg)
        log.info("resume requested but %s has no checkpoint: starting fresh", run_dir)
    rio.atomic_write_text(run_dir / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    rio.atomic_write_text(run_dir / "meta.json", json.dumps(rio.run_metadata(cfg.seed_list), indent=2) + "\n")
    return rio.EvalCSV(run_dir / "eval.csv", columns, resume_episode=resume_episode)


def _check_fresh_start_allowed(run_dir: Path, cfg: TrainConfig) -> None:
    saved_cfg = run_dir / "config.yaml"
    csv_path = run_dir / "eval.csv"
    if not saved_cfg.exists() or not csv_path.exists():
        return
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
