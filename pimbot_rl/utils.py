"""Small standard-library helpers shared by the trainer, the aggregator and the sweep launcher.

Kept free of torch imports so that command-line paths that only read run files stay fast.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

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


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"env": {"name": "er_2_1"}} -> {"env.name": "er_2_1"}`` (lists become JSON strings).

    Examples:
        >>> flatten({"env": {"name": "er_2_1"}, "seeds": [0, 1]})
        {'env.name': 'er_2_1', 'seeds': '[0, 1]'}
    """
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, (list, tuple)):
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
