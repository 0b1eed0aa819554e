"""Every script of ``examples/`` runs (CleanRL-style smoke test: ``--smoke``, in a subprocess).

The examples use only the public API; a broken script, a renamed public name or a changed
signature fails here. Each one must also say in its docstring what it shows and how long it runs.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


def test_the_examples_exist():
    names = {p.name for p in EXAMPLES}
    assert {"lio_escape_room.py", "manipulation.py", "custom_manipulation.py", "pettingzoo_loop.py"} <= names


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_has_a_docstring_and_a_smoke_flag(path):
    source = path.read_text()
    doc = ast.get_docstring(ast.parse(source)) or ""
    assert "What it shows" in doc and "How long it runs" in doc, path.name
    assert "--smoke" in source
    assert "pimbot_rl._" not in source and "from pimbot_rl.trainers.rollout" not in source  # public API only


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs_with_smoke(path, tmp_path):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        "WANDB_MODE": "offline",
        "WANDB_DIR": str(tmp_path),
        "WANDB_SILENT": "true",
    }
    proc = subprocess.run(
        [sys.executable, str(path), "--smoke"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
