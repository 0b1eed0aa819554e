"""The files of a run directory: written so that no kill tears them, read so that damage is never a silent result.

Torch-free (the aggregator and the command line read runs without importing torch); the
checkpoint itself is :mod:`pimbot_rl.trainers.io`'s.

* :func:`atomic_write_bytes` writes to a temporary file in the same directory, fsyncs it and
  renames it over the target: a reader sees the old file or the new one, never half of one.
* :class:`EvalCSV` appends whole rows to ``eval.csv`` and keeps an :class:`EvalRecord` of what
  it has written: the number of rows, of bytes, and the SHA-256 of those bytes. The trainer
  puts the record in every checkpoint and in ``status.json`` after every append, so that
  - a resume checks that the file still holds, byte for byte, what the checkpoint saw, cuts it
    back to exactly that and recomputes the rest (a kill between an append and the next
    checkpoint), and refuses when rows from before the checkpoint are gone or changed, since
    those cannot be recomputed from it;
  - :func:`read_eval_text` gives the aggregator and the report only verified rows: a complete
    run's file must be exactly what was recorded, an unfinished run's rows are those up to the
    last recorded write.
* A file written by a version without records (no ``eval_csv`` entry) is checked for its
  structure instead (:func:`check_eval_lines`): every line whole, every field a number, every
  evaluation a block of the run's seeds in order, episodes increasing.
* :func:`write_status` / :func:`read_status_file`: ``status.json``, whose damage is reported,
  never taken for a missing file.

Every problem is a :class:`RunFileError` whose message names the file and what to do.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import socket
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: what a run's eval.csv cannot recover from tells the user how to go on
_RETRAIN = "restore the file from a backup, or retrain the run from the start with overwrite=true"


class RunFileError(RuntimeError):
    """A file of a run directory is missing, damaged or foreign; the message names it."""


class CheckpointError(RunFileError):
    """A checkpoint is missing, truncated, corrupt, foreign or from an incompatible run."""


class EvalFileError(RunFileError):
    """A run's ``eval.csv`` is not what its checkpoint or ``status.json`` recorded (rows lost, changed or torn)."""


# ----------------------------------------------------------------------------- atomic files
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
    except BaseException as err:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(err, OSError) and err.filename is None:  # name the file (a full disk, ...)
            raise OSError(err.errno, err.strerror, str(path)) from None
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))


def fsync_dir(directory: str | os.PathLike) -> None:
    """Make the renames in ``directory`` durable (a no-op where the filesystem refuses it)."""
    try:
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on directories
        pass


# ----------------------------------------------------------------------------- eval.csv
@dataclass(frozen=True)
class EvalRecord:
    r"""What an :class:`EvalCSV` had written at one moment: data rows, bytes (header included), SHA-256.

    Examples:
        >>> r = EvalRecord.of("episode,seed\n10,0\n".encode())
        >>> r.rows, r.bytes, EvalRecord.from_dict(r.to_dict()) == r
        (1, 18, True)
    """

    rows: int
    bytes: int
    sha256: str

    @classmethod
    def of(cls, data: bytes) -> EvalRecord:
        """The record of a file whose content is ``data`` (a header line, then rows)."""
        return cls(max(0, data.count(b"\n") - 1), len(data), hashlib.sha256(data).hexdigest())

    def to_dict(self) -> dict[str, Any]:
        """``{"rows", "bytes", "sha256"}``, as checkpoints and ``status.json`` hold it."""
        return {"rows": self.rows, "bytes": self.bytes, "sha256": self.sha256}

    @classmethod
    def from_dict(cls, d: Any, source: str = "record") -> EvalRecord | None:
        """The record saved as ``d``; ``None`` if there is none (a file of an older version).

        Raises:
            RunFileError: ``d`` is there but is not a record (a damaged checkpoint or status).
        """
        if d is None:
            return None
        ok = (
            isinstance(d, dict)
            and all(isinstance(d.get(k), int) and not isinstance(d.get(k), bool) for k in ("rows", "bytes"))
            and isinstance(d.get("sha256"), str)
            and len(d["sha256"]) == 64
            and d["rows"] >= 0
            and d["bytes"] >= 0
        )
        if not ok:
            raise RunFileError(f"{source}: its eval.csv record {d!r} is damaged")
        return cls(int(d["rows"]), int(d["bytes"]), str(d["sha256"]))


def _count_rows(data: bytes) -> int:
    return max(0, data.count(b"\n") - 1)


def verified_prefix(path: Path, data: bytes | None, record: EvalRecord, what: str) -> bytes:
    """The first ``record.bytes`` bytes of ``data`` (the file ``path``), checked against ``record``.

    ``what`` says where the record comes from (``"the checkpoint (episode 2000)"``).

    Raises:
        EvalFileError: the file is missing, shorter than recorded, or its recorded part changed.
    """
    if data is None:
        raise EvalFileError(f"{path} is missing, but {what} recorded {record.rows} rows in it")
    if len(data) < record.bytes:
        raise EvalFileError(
            f"{path} is shorter than {what} recorded ({len(data)} of {record.bytes} bytes, "
            f"{record.rows} rows recorded): rows were lost or changed"
        )
    head = data[: record.bytes]
    if hashlib.sha256(head).hexdigest() != record.sha256:
        raise EvalFileError(
            f"{path} was changed or damaged: its first {record.rows} rows are not those {what} recorded"
        )
    return head


def check_eval_lines(
    path: Path, lines: Sequence[str], columns: Sequence[str], seeds: Sequence[int] | None = None
) -> None:
    """Check rows of an ``eval.csv`` without a record: whole, numeric, one row per seed and evaluation.

    Every line has the header's number of fields, every field is a number, episode and seed are
    integers, and every evaluated episode has exactly one row for each of ``seeds`` (without
    them: for the seeds of the first evaluation), in any order.

    Raises:
        EvalFileError: naming the first bad line or evaluation.
    """
    n = len(columns)
    try:
        ep_i, seed_i = list(columns).index("episode"), list(columns).index("seed")
    except ValueError:
        raise EvalFileError(
            f"{path}: its header {','.join(columns)!r} has no episode and seed columns"
        ) from None
    by_episode: dict[int, list[int]] = {}
    for lineno, line in enumerate(lines, start=2):
        fields = line.split(",")
        if len(fields) != n:
            raise EvalFileError(
                f"{path}: line {lineno} has {len(fields)} fields, not {n} (a torn or damaged row)"
            )
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise EvalFileError(
                f"{path}: line {lineno} holds a field that is not a number (a damaged row)"
            ) from None
        ep, seed = values[ep_i], values[seed_i]
        if not (math.isfinite(ep) and ep == int(ep) and math.isfinite(seed) and seed == int(seed)):
            raise EvalFileError(f"{path}: line {lineno} has a non-integer episode or seed (a damaged row)")
        by_episode.setdefault(int(ep), []).append(int(seed))
    expected = sorted(seeds) if seeds is not None else None
    for ep, got in by_episode.items():
        if expected is None:
            expected = sorted(got)
        if sorted(got) != expected:
            raise EvalFileError(
                f"{path}: the evaluation at episode {ep} has rows for seeds {sorted(got)}, not "
                f"{expected}: rows are missing or repeated"
            )


class EvalCSV:
    """The long-format ``eval.csv`` of a run: one row per (evaluation episode, seed).

    Args:
        path: the CSV file.
        columns: column names (the header).
        resume_episode: when resuming, the checkpoint's episode; ``None`` starts a new file.
        record: when resuming, the checkpoint's :class:`EvalRecord` (or its dict): the file is
            checked against it and cut back to exactly what it records. Without one (a
            checkpoint of an older version), the rows up to ``resume_episode`` are kept after a
            structural check (:func:`check_eval_lines`) and a torn last line is dropped.
        seeds: the run's seeds, for the structural check.

    A resumed file whose header is a prefix of ``columns`` (a run started by a version with
    fewer metrics) keeps its header, so upgrading never breaks a resume.

    Raises:
        EvalFileError: the file lost or changed rows from before the checkpoint (they cannot
            be recomputed from it), or has another configuration's columns.

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "eval.csv"
        >>> f = EvalCSV(p, ["episode", "seed", "x"])
        >>> f.append([{"episode": 10, "seed": 0, "x": 0.5}])
        >>> f.record.rows, EvalCSV(p, ["episode", "seed", "x"], 10, f.record).record == f.record
        (1, True)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        columns: Sequence[str],
        resume_episode: int | None = None,
        record: EvalRecord | dict[str, Any] | None = None,
        seeds: Sequence[int] | None = None,
    ):
        self.path = Path(path)
        self.columns = list(columns)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(record, dict):
            record = EvalRecord.from_dict(record, f"the checkpoint of {self.path.parent}")
        if resume_episode is None:
            self._start(self._header())
        elif record is not None:
            self._resume_recorded(resume_episode, record)
        else:
            self._resume_legacy(resume_episode, seeds)

    def _header(self) -> bytes:
        return (",".join(self.columns) + "\n").encode("utf-8")

    def _start(self, content: bytes, write: bool = True) -> None:
        if write:
            atomic_write_bytes(self.path, content)
        self._hash = hashlib.sha256(content)
        self._rows = _count_rows(content)
        self._bytes = len(content)

    def _read(self) -> bytes | None:
        try:
            return self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as err:
            raise EvalFileError(f"{self.path} could not be read: {err.strerror or err}") from None

    def _check_header(self, content: bytes) -> None:
        try:
            header = content.split(b"\n", 1)[0].decode("utf-8")
        except UnicodeDecodeError:
            raise EvalFileError(f"{self.path} has a damaged header") from None
        saved = header.split(",")
        if len(saved) < len(self.columns) and self.columns[: len(saved)] == saved:
            # written by a version that had fewer (trailing) columns: the run keeps its header
            self.columns = saved
        if saved != self.columns:
            raise EvalFileError(
                f"{self.path} has columns {header!r}, expected {self.columns}; "
                "it belongs to a different configuration"
            )

    def _resume_recorded(self, episode: int, record: EvalRecord) -> None:
        data = self._read()
        what = f"the checkpoint (episode {episode})"
        if data is None and record.rows == 0 and record.sha256 == EvalRecord.of(self._header()).sha256:
            self._start(self._header())  # nothing was evaluated before the checkpoint
            return
        try:
            head = verified_prefix(self.path, data, record, what)
        except EvalFileError as err:
            raise EvalFileError(
                f"{err}; those rows cannot be recomputed from the checkpoint: {_RETRAIN}"
            ) from None
        self._check_header(head)
        # rows past the checkpoint (a kill before the next one) are recomputed identically
        self._start(head, write=len(data) != len(head))

    def _resume_legacy(self, episode: int, seeds: Sequence[int] | None) -> None:
        data = self._read()
        if data is None or not data.strip():
            if episode > 0 and data is None:
                raise EvalFileError(
                    f"{self.path} is missing, but the checkpoint is at episode {episode}: its rows "
                    f"cannot be recomputed from the checkpoint; {_RETRAIN}"
                )
            self._start(self._header())
            return
        self._check_header(data)
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise EvalFileError(f"{self.path} is damaged (not UTF-8 text); {_RETRAIN}") from None
        lines = text.split("\n")
        complete = lines[1:] if text.endswith("\n") else lines[1:-1]  # a torn last line goes
        ep_idx = self.columns.index("episode")
        kept = []
        for line in complete:
            if not line:
                continue
            fields = line.split(",")
            try:
                row_episode = float(fields[ep_idx]) if len(fields) == len(self.columns) else None
            except ValueError:
                row_episode = None
            if row_episode is not None and row_episode > episode:
                continue  # past the checkpoint: recomputed
            kept.append(line)
        try:
            check_eval_lines(self.path, kept, self.columns, seeds)
        except EvalFileError as err:
            raise EvalFileError(
                f"{err}; rows before the checkpoint (episode {episode}) cannot be recomputed: {_RETRAIN}"
            ) from None
        content = ("\n".join([lines[0], *kept]) + "\n").encode("utf-8")
        self._start(content, write=content != data)

    @property
    def record(self) -> EvalRecord:
        """What the file holds now (rows, bytes, SHA-256), as written by this object."""
        return EvalRecord(self._rows, self._bytes, self._hash.hexdigest())

    def append(self, rows: Sequence[dict[str, Any]]) -> None:
        """Append complete rows with a single write, then flush and fsync.

        A short write is continued; if the write fails (disk full, ...) the file is cut back
        to its previous length, so it never ends with (or later contains) a torn row.
        """
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        for row in rows:
            writer.writerow([_fmt(row.get(c, float("nan"))) for c in self.columns])
        data = buf.getvalue().encode("utf-8")
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            size = os.fstat(fd).st_size
            try:
                view = memoryview(data)
                while view:
                    written = os.write(fd, view)
                    view = view[written:]
                os.fsync(fd)
            except BaseException as err:
                try:
                    os.ftruncate(fd, size)
                except OSError:  # pragma: no cover - resume cuts the file back to its record anyway
                    pass
                if isinstance(err, OSError) and err.filename is None:
                    raise OSError(err.errno, err.strerror, str(self.path)) from None
                raise
        finally:
            os.close(fd)
        self._hash.update(data)
        self._rows += len(rows)
        self._bytes += len(data)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def read_eval_text(
    path: str | os.PathLike,
    record: EvalRecord | None,
    *,
    complete: bool,
    seeds: Sequence[int] | None = None,
    last_episode: int | None = None,
) -> str:
    """The verified text of a run's ``eval.csv`` (header and rows).

    With a ``record`` (the run's ``status.json``): a complete run's file must be exactly what
    was recorded; of an unfinished run, the rows up to the last recorded write (rows appended
    after it, by a process killed before it could record them, are left out). Without one
    (a run of an older version): :func:`check_eval_lines`, a torn last line of an unfinished
    run left out. With ``last_episode`` (a complete run's last episode), the last evaluation
    must be at that episode.

    Raises:
        EvalFileError: naming the file and what is wrong with it.
    """
    text = _read_eval_text(path, record, complete, seeds)
    if last_episode is not None:
        lines = text.rstrip("\n").split("\n")
        header = lines[0].split(",")
        last = None
        if len(lines) > 1 and "episode" in header:
            try:
                last = float(lines[-1].split(",")[header.index("episode")])
            except (ValueError, IndexError):
                last = None
        if last != last_episode:
            shown = "none" if last is None else f"{last:g}"
            raise EvalFileError(
                f"{path}: the complete run's last evaluation is at episode {shown}, not at its last "
                f"episode {last_episode}: rows are missing"
            )
    return text


def _read_eval_text(
    path: str | os.PathLike, record: EvalRecord | None, complete: bool, seeds: Sequence[int] | None
) -> str:
    path = Path(path)
    try:
        data: bytes | None = path.read_bytes()
    except FileNotFoundError:
        data = None
    except OSError as err:
        raise EvalFileError(f"{path} could not be read: {err.strerror or err}") from None
    if record is not None:
        head = verified_prefix(path, data, record, "status.json")
        if complete and len(head) != len(data):
            raise EvalFileError(
                f"{path} has {len(data) - len(head)} bytes after the {record.rows} rows status.json "
                "recorded for the complete run: it was changed"
            )
        return head.decode("utf-8")
    if data is None:
        raise EvalFileError(f"{path} is missing")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise EvalFileError(f"{path} is damaged (not UTF-8 text)") from None
    lines = text.split("\n")
    if not lines[0].strip():
        raise EvalFileError(f"{path} has no header")
    rows = lines[1:] if text.endswith("\n") else lines[1:-1]
    if not text.endswith("\n") and complete:
        raise EvalFileError(f"{path} ends with a torn row")
    rows = [r for r in rows if r]
    check_eval_lines(path, rows, lines[0].split(","), seeds)
    return "\n".join([lines[0], *rows]) + "\n"


# ----------------------------------------------------------------------------- status.json
def write_status(run_dir: str | os.PathLike, **fields: Any) -> None:
    """Write ``run_dir/status.json`` atomically (``status``: running/complete/failed/interrupted).

    The host, pid and time of the update are added, so that a collector can tell a run that
    is still going from one whose process was killed.
    """
    fields.setdefault("host", socket.gethostname())
    fields.setdefault("pid", os.getpid())
    fields["updated_at"] = time.time()
    atomic_write_text(Path(run_dir) / "status.json", json.dumps(fields, indent=2, sort_keys=True) + "\n")


def read_status_file(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The run's ``status.json`` as a dict; ``None`` if there is none.

    Raises:
        RunFileError: it exists but cannot be read, is not JSON, or holds no mapping.
    """
    path = Path(run_dir) / "status.json"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except UnicodeDecodeError:
        raise RunFileError(f"{path} is damaged (not UTF-8 text)") from None
    except OSError as err:
        raise RunFileError(f"{path} could not be read: {err.strerror or err}") from None
    try:
        status = json.loads(text)
    except json.JSONDecodeError as err:
        raise RunFileError(f"{path} is damaged (not JSON: {err.msg} at line {err.lineno})") from None
    if not isinstance(status, dict):
        raise RunFileError(f"{path} is damaged (it holds a {type(status).__name__}, not a mapping)")
    return status


def verify_complete_run(run_dir: str | os.PathLike, status: dict[str, Any]) -> None:
    """Check that a run whose ``status`` says complete has the whole ``eval.csv`` it recorded.

    Raises:
        RunFileError: naming the file (``eval.csv`` or a damaged record in ``status.json``).
    """
    run_dir = Path(run_dir)
    record = EvalRecord.from_dict(status.get("eval_csv"), str(run_dir / "status.json"))
    seeds = status.get("seeds")
    if not (isinstance(seeds, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in seeds)):
        seeds = None
    episode = status.get("episode")
    read_eval_text(
        run_dir / "eval.csv",
        record,
        complete=True,
        seeds=seeds,
        last_episode=episode if isinstance(episode, int) and not isinstance(episode, bool) else None,
    )


def read_status(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The run's ``status.json`` as a dict; ``None`` if it is missing or damaged (:func:`read_status_file` tells which)."""
    try:
        return read_status_file(run_dir)
    except RunFileError:
        return None
