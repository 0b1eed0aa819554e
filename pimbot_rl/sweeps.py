"""The sweep API under its earlier name: a re-export, kept for users' imports (docs/SWEEPS.md).

The code lives in :mod:`pimbot_rl.experiments.task` (what a multirun job does with its run
directory: :func:`prepare_job`, :func:`job_container`, ...) and
:mod:`pimbot_rl.experiments.launch` (launcher plugins and :func:`launch`). Import from there:
nothing inside the package imports this module, and patching a name here (``monkeypatch``)
does not reach the code that uses it.
"""

from __future__ import annotations

from pimbot_rl.config.compose import CONFIG_DIR
from pimbot_rl.experiments.launch import (
    LAUNCHER_PLUGINS,
    JobLostError,
    MissingLauncherError,
    launch,
    launcher_available,
    launcher_choice,
    require_launcher,
)
from pimbot_rl.experiments.task import (
    ALIVE_WITHIN_S,
    SweepJobError,
    config_differences,
    default_run_dir_value,
    in_multirun,
    job_container,
    job_failed,
    mark_failed,
    output_dir,
    prepare_job,
    same_config,
    skipped,
    stop_gracefully_on_submitit_signal,
)


def __getattr__(name: str):
    # RUN_ONLY_KEYS lives in the config module (which imports torch): looked up on first use
    if name == "RUN_ONLY_KEYS":
        from pimbot_rl.config.schema import RUN_ONLY_FIELDS

        return RUN_ONLY_FIELDS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ALIVE_WITHIN_S",
    "CONFIG_DIR",
    "LAUNCHER_PLUGINS",
    "JobLostError",
    "MissingLauncherError",
    "SweepJobError",
    "config_differences",
    "default_run_dir_value",
    "in_multirun",
    "job_container",
    "job_failed",
    "launch",
    "launcher_available",
    "launcher_choice",
    "mark_failed",
    "output_dir",
    "prepare_job",
    "require_launcher",
    "same_config",
    "skipped",
    "stop_gracefully_on_submitit_signal",
]
