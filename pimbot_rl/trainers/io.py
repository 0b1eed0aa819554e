"""Crash-safe files of a run: atomic checkpoints loaded safely, the run lock; and the rest re-exported.

* :func:`save_checkpoint` writes atomically (:func:`~pimbot_rl.runfiles.atomic_write_bytes`:
  temp file in the same directory, fsync, rename), so a reader (or a resumed run) sees the old
  or the new file, never half of one.
* :func:`load_checkpoint` uses ``torch.load(weights_only=True)`` — no code is ever executed —
  after checking that the file is a torch zip archive whose members all pass their CRC32
  check (a flipped bit is an error, never a silently different parameter), and turns any
  failure into a :class:`CheckpointError` naming the file.
* :class:`RunLock` is an advisory ``flock`` on ``run_dir/.lock`` held while a run trains, so a
  second process can never write into (or delete) a run that is still going; the kernel
  releases it when the process dies, even by SIGKILL.
* ``eval.csv`` (:class:`EvalCSV`, with its integrity record) and ``status.json`` are written by
  :mod:`pimbot_rl.runfiles` (torch-free, so that readers of runs need no torch) and re-exported
  here.
"""

from __future__ import annotations

import errno
import io
import os
import re
import socket
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch

from pimbot_rl.runfiles import (
    CheckpointError,
    EvalCSV,
    EvalFileError,
    EvalRecord,
    RunFileError,
    atomic_write_bytes,
    atomic_write_text,
    fsync_dir,
    read_status,
    read_status_file,
    write_status,
)
from pimbot_rl.utils import git_commit

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "EvalCSV",
    "EvalFileError",
    "EvalRecord",
    "RunFileError",
    "RunLock",
    "RunLockedError",
    "atomic_write_bytes",
    "atomic_write_text",
    "fsync_dir",
    "load_checkpoint",
    "read_status",
    "read_status_file",
    "remove_stale_temp_files",
    "run_metadata",
    "save_checkpoint",
    "write_status",
]

CHECKPOINT_FORMAT = 1


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """Save ``state`` (tensors, numbers, strings, lists, dicts) atomically."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "producer": "pimbot_rl", **state}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`, safely.

    Nothing in the file is ever executed: it must be a torch zip archive (checked before torch
    sees it), every member must pass its CRC32 check, and it is read with
    ``torch.load(weights_only=True)``, which refuses pickled code and classes.

    Raises:
        CheckpointError: naming ``path`` if it is missing, unreadable, empty, truncated,
            corrupt, not a pimbot_rl checkpoint or of an unknown format.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is not a regular file")
    try:
        with open(path, "rb") as f:
            head = f.read(4)
        if not head:
            raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
        if head != b"PK\x03\x04":
            raise CheckpointError(
                f"checkpoint {path} is not a torch checkpoint archive (corrupt, truncated or a "
                "foreign file); refusing to unpickle it"
            )
        try:
            with zipfile.ZipFile(path) as zf:
                bad = zf.testzip()
        except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError, NotImplementedError) as err:
            raise CheckpointError(
                f"checkpoint {path} is a damaged archive (truncated or corrupt): {_first_line(err)}"
            ) from None
        if bad is not None:
            raise CheckpointError(f"checkpoint {path} is corrupt: member {bad!r} fails its CRC check")
    except OSError as err:
        raise CheckpointError(f"checkpoint {path} could not be read: {err.strerror or err}") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt/foreign files
        raise CheckpointError(
            f"checkpoint {path} could not be loaded safely: {_torch_load_reason(err)}"
        ) from None
    if not isinstance(state, dict) or state.get("producer") != "pimbot_rl":
        what = (
            f"a dict with keys {sorted(map(str, state))[:8]}"
            if isinstance(state, dict)
            else type(state).__name__
        )
        raise CheckpointError(
            f"checkpoint {path} is not a pimbot_rl checkpoint (it holds {what}, without producer='pimbot_rl')"
        )
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {state.get('format')!r}; this version reads {CHECKPOINT_FORMAT}"
        )
    return state


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _first_line(err: BaseException) -> str:
    text = _ANSI.sub("", str(err)).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _torch_load_reason(err: BaseException) -> str:
    """A short, truthful reason for a failed ``torch.load`` (never torch's advice to unpickle)."""
    text = _ANSI.sub("", str(err))
    if "Weights only load failed" in text:
        m = re.search(r"WeightsUnpickler error: ([^\n]*)", text)
        detail = m.group(1).split(" Please ")[0].strip() if m else ""
        detail = f" ({detail})" if detail else ""
        return (
            "it is corrupt or holds objects (pickled code or classes) that the safe weights-only "
            f"loader refuses{detail}"
        )
    return f"{type(err).__name__}: {_first_line(err)}"


class RunLock:
    """An exclusive advisory lock on ``run_dir/.lock`` (``flock``), held while a run trains.

    A second trainer on the same run directory gets a :class:`RunLockedError` instead of
    writing into (or deleting the files of) a run that is still going. The kernel drops the
    lock when the holder exits or is killed, so a crashed run never leaves a stale lock.
    On filesystems without ``flock`` the lock is a no-op.
    """

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.path = Path(run_dir) / ".lock"
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        """Take the lock, or raise :class:`RunLockedError`, and write this pid in the file; returns ``self``."""
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                try:
                    holder = os.read(fd, 64).decode("ascii", "replace").strip() or "?"
                except OSError:  # pragma: no cover
                    holder = "?"
                os.close(fd)
                raise RunLockedError(
                    f"run_dir {self.path.parent} is in use by another training process (pid {holder}); "
                    "wait for it to finish or stop it first"
                ) from None
            os.close(fd)  # pragma: no cover - no flock on this filesystem: run unlocked
            return self
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode("ascii"))
        self._fd = fd
        return self

    def release(self) -> None:
        """Drop the lock (nothing if it is not held)."""
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


class RunLockedError(RuntimeError):
    """Another live process holds the run directory's lock."""


def remove_stale_temp_files(directory: str | os.PathLike) -> list[Path]:
    """Delete the ``.NAME.*.tmp`` files a killed :func:`atomic_write_bytes` left behind.

    Only call it while holding the directory's :class:`RunLock` (a live writer's temp file
    must not be removed). Returns the removed paths.
    """
    removed = []
    for p in Path(directory).glob(".*.tmp"):
        try:
            p.unlink()
            removed.append(p)
        except OSError:  # pragma: no cover
            pass
    return removed


def run_metadata(seeds: list[int]) -> dict[str, Any]:
    """Provenance of a run: git commit of the code, package versions, seeds, host, command.

    In a Ray task (``hydra/launcher=ray``) it adds the id of the Ray node that ran it (``ray_node_id``).
    """
    import platform
    import sys
    from importlib import metadata

    versions = {}
    for pkg in (
        "pimbot-rl",
        "torch",
        "torchrl",
        "tensordict",
        "numpy",
        "pettingzoo",
        "pybullet",
        "hydra-core",
    ):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    commit, dirty = git_commit()
    return {
        "git_commit": commit,
        "git_dirty": dirty,
        "versions": versions,
        "python": platform.python_version(),
        "seeds": list(seeds),
        "host": socket.gethostname(),
        "argv": list(sys.argv),
        "started_at": time.time(),
        **_ray_node(),
    }


def _ray_node() -> dict[str, Any]:
    """``{"ray_node_id": ...}`` inside a Ray worker, else nothing (Ray is never imported here)."""
    import sys

    ray = sys.modules.get("ray")
    if ray is None:
        return {}
    try:
        if not ray.is_initialized():
            return {}
        return {"ray_node_id": ray.get_runtime_context().get_node_id()}
    except Exception:  # pragma: no cover - provenance is best effort
        return {}
