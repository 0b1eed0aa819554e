"""The package's imports point one way (the import-linter contract in pyproject.toml)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_layers_contract_is_kept():
    exe = Path(sys.executable).with_name("lint-imports")
    cmd = str(exe) if exe.exists() else shutil.which("lint-imports")
    assert cmd, "import-linter is part of the dev extra: pip install -e '.[dev]'"
    out = subprocess.run([cmd, "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "1 kept, 0 broken" in out.stdout


def test_the_old_schema_path_is_the_schema():
    import pimbot_rl.config.schema as schema
    import pimbot_rl.trainers.config as old
    from pimbot_rl.trainers import TrainConfig

    assert old is schema and TrainConfig is schema.TrainConfig


def test_no_module_imports_itself_back_at_run_time():
    """Not even through imports deferred into functions (``tools/import_graph.py`` counts them):
    ``transforms._base -> act -> groups -> _base`` was the last such circle."""
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "import_graph.py")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "circles between modules (0):" in out.stdout, out.stdout
    assert "circles between parts: none" in out.stdout, out.stdout
