"""The import paths of before the layering (issue 13) still give the same objects.

``pimbot_rl.sweeps`` and ``pimbot_rl.experiments.cli`` are re-exports kept for users' imports;
``pimbot_rl.cli`` re-exports ``compose_config``, ``one_line``, ``EXIT_NONFINITE`` and
``train_task``. Nothing inside the package imports through them.
"""

from __future__ import annotations

import subprocess
import sys


def test_sweeps_re_exports_the_job_and_launcher_api():
    from pimbot_rl import sweeps
    from pimbot_rl.experiments import launch, task

    for name in sweeps.__all__:
        obj = getattr(sweeps, name)
        assert any(getattr(home, name, None) is obj for home in (task, launch)), name
    assert sweeps.prepare_job.__module__ == "pimbot_rl.experiments.task"
    assert sweeps.JobLostError.__module__ == "pimbot_rl.experiments.launch"


def test_cli_and_experiments_cli_re_exports():
    from pimbot_rl import cli, utils
    from pimbot_rl.config import compose
    from pimbot_rl.experiments import cli as experiments_cli
    from pimbot_rl.experiments import reproduce, task

    assert cli.compose_config is compose.compose_config
    assert (cli.one_line, cli.EXIT_NONFINITE) == (utils.one_line, utils.EXIT_NONFINITE)
    assert cli.train_task is task.train_task
    assert experiments_cli.portable_command is reproduce.portable_command


def test_the_command_line_imports_neither_torch_nor_pandas_before_a_command_runs():
    code = (
        "import sys, pimbot_rl.cli, pimbot_rl.sweeps; "
        "bad = [m for m in ('torch', 'pandas') if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
