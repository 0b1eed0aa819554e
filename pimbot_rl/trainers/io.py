"""Crash-safe files of a run: atomic checkpoints, append-only CSV without torn rows, status.

* :func:`atomic_write_bytes` writes to a temporary file in the same directory, fsyncs it and
  renames it over the target, so a reader (or a resumed run) sees the old or the new file,
  never half of one.
* :class:`EvalCSV` appends whole rows with one ``write`` + ``flush`` + ``fsync`` and, when a
  run resumes, drops a torn last line and every row past the checkpoint.
* :func:`load_checkpoint` uses ``torch.load(weights_only=True)`` — no code is ever executed —
  and turns any failure into a :class:`CheckpointError` naming the file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import socket
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupt, foreign or from an incompatible run."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same dir + fsync + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on directories
        pass


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> None:
    """Save ``state`` (tensors, numbers, strings, lists, dicts) atomically."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "producer": "pimbot_rl", **state}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`, safely.

    Raises:
        CheckpointError: naming ``path`` if it is missing, unreadable, truncated, corrupt,
            not a pimbot_rl checkpoint or of an unknown format.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt/foreign files
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"checkpoint {path} could not be loaded safely (corrupt, truncated or not a "
            f"pimbot_rl checkpoint): {reason}"
        ) from None
    if not isinstance(state, dict) or state.get("producer") != "pimbot_rl":
        raise CheckpointError(f"checkpoint {path} is not a pimbot_rl checkpoint")
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {state.get('format')!r}; this version reads {CHECKPOINT_FORMAT}"
        )
    return state


class EvalCSV:
    """The long-format ``eval.csv`` of a run: one row per (evaluation episode, seed).

    Args:
        path: the CSV file.
        columns: column names (the header).
        resume_episode: when resuming, keep only rows with ``episode <= resume_episode`` (and
            drop a torn last line); ``None`` starts a new file.
    """

    def __init__(self, path: str | os.PathLike, columns: Sequence[str], resume_episode: int | None = None):
        self.path = Path(path)
        self.columns = list(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_episode is not None and self.path.exists():
            self._truncate(resume_episode)
        else:
            atomic_write_text(self.path, ",".join(self.columns) + "\n")

    def _truncate(self, episode: int) -> None:
        text = self.path.read_text(encoding="utf-8")
        lines = text.split("\n")
        if not lines or lines[0].split(",") != self.columns:
            raise CheckpointError(
                f"{self.path} has columns {lines[0] if lines else ''!r}, expected {self.columns}; "
                "it belongs to a different configuration"
            )
        kept = [lines[0]]
        ep_idx = self.columns.index("episode")
        complete = lines[1:-1] if not text.endswith("\n") else lines[1:]
        for line in complete:
            if not line:
                continue
            fields = line.split(",")
            if len(fields) != len(self.columns):
                continue  # torn row
            if int(float(fields[ep_idx])) <= episode:
                kept.append(line)
        atomic_write_text(self.path, "\n".join(kept) + "\n")

    def append(self, rows: Sequence[dict[str, Any]]) -> None:
        """Append complete rows with a single write, then flush and fsync."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        for row in rows:
            writer.writerow([_fmt(row.get(c, float("nan"))) for c in self.columns])
        data = buf.getvalue().encode("utf-8")
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def write_status(run_dir: str | os.PathLike, **fields: Any) -> None:
    """Write ``run_dir/status.json`` atomically (``status``: running/complete/failed/interrupted).

    The host, pid and time of the update are added, so that a collector can tell a run that
    is still going from one whose process was killed.
    """
    fields.setdefault("host", socket.gethostname())
    fields.setdefault("pid", os.getpid())
    fields["updated_at"] = time.time()
    atomic_write_text(Path(run_dir) / "status.json", json.dumps(fields, indent=2, sort_keys=True) + "\n")


def run_metadata(seeds: list[int]) -> dict[str, Any]:
    """Provenance of a run: git commit of the code, package versions, seeds, host, command."""
    import platform
    import subprocess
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
    commit, dirty = None, None
    repo = Path(__file__).resolve().parents[2]
    try:
        commit = (
            subprocess.run(
                ["git", "-C", str(repo), "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                timeout=5,
                check=True,
            ).stdout.strip()
            or None
        )
        dirty = bool(
            subprocess.run(
                ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                timeout=5,
                check=True,
            ).stdout.strip()
        )
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "git_commit": commit,
        "git_dirty": dirty,
        "versions": versions,
        "python": platform.python_version(),
        "seeds": list(seeds),
        "host": socket.gethostname(),
        "argv": list(sys.argv),
        "started_at": time.time(),
    }


def read_status(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    path = Path(run_dir) / "status.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
