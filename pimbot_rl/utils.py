"""Small standard-library helpers shared by the trainer, the aggregator, the sweeps and the CLI.

Kept free of torch imports so that command-line paths that only read run files stay fast.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, NoReturn

_REPO = Path(__file__).resolve().parents[1]


def git_commit(short: bool = False) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the checkout this package runs from; ``(None, None)`` outside git."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(_REPO), *args], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", *(["--short"] if short else []), "HEAD") or None
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit, dirty


def flatten(d: dict[str, Any], prefix: str = "", *, lists_as_json: bool = True) -> dict[str, Any]:
    """``{"env": {"name": "er_2_1"}} -> {"env.name": "er_2_1"}`` (lists become JSON strings).

    ``lists_as_json=False`` keeps lists and tuples as they are: to compare two configs field by
    field with ``==`` (``[1] == [1.0]``, any element type), where a table cell or a logged
    hyperparameter wants one string per field.

    Examples:
        >>> flatten({"env": {"name": "er_2_1"}, "seeds": [0, 1]})
        {'env.name': 'er_2_1', 'seeds': '[0, 1]'}
        >>> flatten({"env": {"name": "er_2_1"}, "seeds": [0, 1]}, lists_as_json=False)
        {'env.name': 'er_2_1', 'seeds': [0, 1]}
    """
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + ".", lists_as_json=lists_as_json))
        elif lists_as_json and isinstance(v, (list, tuple)):
            out[key] = json.dumps(list(v))
        else:
            out[key] = v
    return out


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - another user's process
        return True
    return True


#: exit code of ``pimbot-rl train`` when the run diverged (NaN/inf, a ``NonFiniteError``); usage
#: and configuration errors exit 2 (:func:`fail`), SIGINT / SIGTERM 130 / 143
EXIT_NONFINITE = 3


def fail(message: object, code: int = 2) -> NoReturn:
    """Report an error of a ``pimbot-rl`` command as one line on stderr, and exit with ``code``.

    The line is ``pimbot-rl: error: MESSAGE`` with ``MESSAGE`` collapsed by :func:`one_line`:
    what the command line and a training job (:func:`pimbot_rl.experiments.task.train_task`)
    print for every error that is not a bug.
    """
    print(f"pimbot-rl: error: {one_line(message)}", file=sys.stderr)
    raise SystemExit(code)


def one_line_errors(parser: Any, command: str) -> Any:
    """Make an ``argparse`` parser report a bad argument as :func:`fail` does (one line, exit 2).

    argparse's own report is its usage (several lines) then the error; the command's ``--help``
    still shows the usage.
    """
    parser.error = lambda message: fail(f"{command}: {message} (see pimbot-rl {command} --help)")
    return parser


_NOISE_PREFIXES = (
    "object_type=",
    "See https://hydra.cc",
    "Set the environment variable HYDRA_FULL_ERROR",
    "Traceback (most recent call last)",
)


def one_line(message: object) -> str:
    """Collapse a (Hydra / OmegaConf / argparse) error message into one readable line.

    ``full_key: x`` lines become ``(full_key: x)``, option lists (``Available options in
    'env':`` followed by one option per line) become comma-separated, and Hydra's hints about
    stack traces and its config search path are dropped.
    """
    lines = [ln.strip() for ln in str(message).splitlines()]
    parts: list[str] = []
    listing: list[str] | None = None
    for ln in lines:
        if not ln:
            listing = None
            continue
        if ln.startswith("Config search path"):
            break
        if ln.startswith(_NOISE_PREFIXES):
            continue
        if ln.startswith("full_key:") and parts:
            parts[-1] += f" ({ln})"
            continue
        if listing is not None:
            listing.append(ln)
            continue
        parts.append(ln)
        if ln.endswith(":"):
            listing = []
            parts[-1] = ln[:-1]
            parts.append(listing)  # type: ignore[arg-type]
    out = []
    for part in parts:
        if isinstance(part, list):
            if part and out:
                out[-1] += ": " + ", ".join(part)
        elif part:
            out.append(part)
    text = "; ".join(o.rstrip(".") if i < len(out) - 1 else o for i, o in enumerate(out))
    text = text or type(message).__name__
    return text.replace("\t", " ")
