"""Hydra launchers for multiruns: ``pimbot-rl train -m`` and ``pimbot-rl reproduce --launcher`` (docs/SWEEPS.md).

* **Launchers are optional extras.** ``hydra/launcher=joblib|submitit_local|submitit_slurm|slurm``
  without the plugin installed is a one-line error that says to install ``pimbot-rl[sweeps]``;
  ``hydra/launcher=ray`` (our own plugin, ``hydra_plugins/pimbot_ray_launcher``) without Ray
  says to install ``pimbot-rl[ray]``.
* :func:`launch` runs an explicit list of jobs as one multirun; every job runs
  :func:`pimbot_rl.experiments.task.train_task`, which also decides what a job does with its
  run directory (skip a complete run, resume an unfinished one).

This module imports neither pandas nor torch at import time.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Sequence
from pathlib import Path

from pimbot_rl.config.compose import COMPOSE_LOCK, CONFIG_DIR
from pimbot_rl.experiments.task import SweepJobError, train_task

#: hydra/launcher choice -> (modules that must be importable, what is missing without them,
#: the pimbot-rl extra that installs it)
LAUNCHER_PLUGINS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "joblib": (
        ("hydra_plugins.hydra_joblib_launcher", "joblib"),
        "the hydra-joblib-launcher Hydra plugin",
        "sweeps",
    ),
    "submitit_local": (
        ("hydra_plugins.hydra_submitit_launcher", "submitit"),
        "the hydra-submitit-launcher Hydra plugin",
        "sweeps",
    ),
    "submitit_slurm": (
        ("hydra_plugins.hydra_submitit_launcher", "submitit"),
        "the hydra-submitit-launcher Hydra plugin",
        "sweeps",
    ),
    # pimbot_rl/configs/hydra/launcher/slurm.yaml: submitit_slurm with our defaults
    "slurm": (
        ("hydra_plugins.hydra_submitit_launcher", "submitit"),
        "the hydra-submitit-launcher Hydra plugin",
        "sweeps",
    ),
    # our own plugin (hydra_plugins/pimbot_packed_launcher): the jobs that can share a batch train
    # as one process (pimbot_rl.experiments.packing); needs nothing beyond pimbot-rl itself
    "packed": (("hydra_plugins.pimbot_packed_launcher",), "the pimbot_packed_launcher plugin", ""),
    # our own plugin (hydra_plugins/pimbot_ray_launcher, part of this package) on Ray's task API
    "ray": (("hydra_plugins.pimbot_ray_launcher", "ray"), "Ray (the ray package)", "ray"),
}


class MissingLauncherError(RuntimeError):
    """A Hydra launcher was asked for but its plugin is not installed."""


class JobLostError(SweepJobError):
    """A launcher lost a job without a result (its worker or node died).

    It is reported like a failed job (one line, exit 1), and re-launching resumes it from its
    checkpoint.
    """

    _pimbot_task = True  # a failure of the job, not a usage error of the command


def launcher_choice(argv: Sequence[str]) -> str | None:
    """The ``hydra/launcher=NAME`` of a command line, if any (the last one wins, as in Hydra)."""
    name = None
    for arg in argv:
        key, sep, value = arg.lstrip("+").partition("=")
        if sep and key == "hydra/launcher":
            name = value.strip()
    return name


def launcher_available(name: str) -> bool:
    """Whether the modules the launcher ``name`` needs (:data:`LAUNCHER_PLUGINS`) are installed."""
    modules = LAUNCHER_PLUGINS.get(name, ((), "", ""))[0]
    for module in modules:
        try:
            if importlib.util.find_spec(module) is None:
                return False
        except (ImportError, ValueError):
            return False
    return True


def require_launcher(name: str | None) -> None:
    """Raise :class:`MissingLauncherError` (naming the extra to install) if ``name`` is not installed."""
    if name is None or name not in LAUNCHER_PLUGINS or launcher_available(name):
        return
    _, what, extra = LAUNCHER_PLUGINS[name]
    label = "sweep" if extra == "sweeps" else extra.capitalize()
    raise MissingLauncherError(
        f"hydra/launcher={name} needs {what}, which is not installed; install the {label} "
        f"extras: pip install 'pimbot-rl[{extra}]'"
    )


def launch(
    hydra_overrides: Sequence[str],
    job_overrides: Sequence[Sequence[str]],
    *,
    initial_job_idx: int = 0,
    save_to: str | os.PathLike | None = None,
):
    """Run heterogeneous ``pimbot-rl train`` jobs through the configured Hydra launcher.

    ``hydra_overrides`` configure the multirun (``hydra/launcher=...``, ``hydra.sweep.dir=...``,
    ``hydra.launcher.*``); each entry of ``job_overrides`` is one job's own overrides. This is
    what Hydra's basic sweeper does with the cartesian product of a ``-m`` command line, with an
    explicit list of jobs instead: every job runs :func:`~pimbot_rl.experiments.task.train_task`
    exactly as ``pimbot-rl train -m`` does. Returns Hydra's ``JobReturn`` list (in order).
    """
    from hydra import initialize_config_dir
    from hydra._internal.callbacks import Callbacks
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.plugins import Plugins
    from hydra.types import HydraContext, RunMode
    from omegaconf import OmegaConf

    bad = [o for o in hydra_overrides if not o.lstrip("+~").startswith(("hydra.", "hydra/"))]
    if bad:
        raise ValueError(f"not Hydra overrides (they must start with hydra. or hydra/): {bad}")
    require_launcher(launcher_choice(hydra_overrides))
    with (
        COMPOSE_LOCK,
        initialize_config_dir(config_dir=str(CONFIG_DIR), job_name="train", version_base=None),
    ):
        hydra = GlobalHydra.instance().hydra
        assert hydra is not None
        cfg = hydra.compose_config(
            config_name="config",
            overrides=["hydra.mode=MULTIRUN", *hydra_overrides],
            run_mode=RunMode.MULTIRUN,
            with_log_configuration=True,
        )
        if save_to is not None:
            Path(save_to).parent.mkdir(parents=True, exist_ok=True)
            OmegaConf.save(cfg, save_to)
        callbacks = Callbacks(cfg)
        context = HydraContext(config_loader=hydra.config_loader, callbacks=callbacks)
        callbacks.on_multirun_start(config=cfg, config_name="config")
        launcher = Plugins.instance().instantiate_launcher(
            hydra_context=context, task_function=train_task, config=cfg
        )
        returns = launcher.launch([list(o) for o in job_overrides], initial_job_idx=initial_job_idx)
        callbacks.on_multirun_end(config=cfg, config_name="config")
    return list(returns)
