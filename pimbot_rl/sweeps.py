"""Hydra multiruns of ``pimbot-rl train -m`` and of ``pimbot-rl reproduce --launcher`` (docs/SWEEPS.md).

* **One run directory per job.** In a multirun the default ``run_dir`` (the deterministic
  ``runs/ENV/ALGO-MANIP-DEFENCE/seedSxN`` of ``config.yaml``) would be the same for jobs that
  differ in, e.g., ``algorithm.lr_actor``; there it becomes the job's Hydra output directory
  ``hydra.sweep.dir/hydra.sweep.subdir``. An explicit ``run_dir=...`` still wins, and single runs
  keep the deterministic default. This is decided in the task, from the job's Hydra config, and
  not by a ``${hydra:...}`` interpolation in ``config.yaml``: :func:`pimbot_rl.cli.compose_config`
  has no Hydra runtime (``${hydra:...}`` would fail there, or silently read the runtime of the
  last job run in the same process).
* **Re-launching is safe.** In a multirun a job whose run directory already holds a *complete*
  run of the same resolved configuration is skipped (exit 0, reported as skipped); an
  unfinished one (interrupted, killed, timed out) resumes from its checkpoint
  (``resume=true`` semantics); a directory holding a run of a *different* configuration fails
  that job and is never touched. ``overwrite=true`` starts every job afresh, ``resume=true``
  resumes without these checks. Single runs are unchanged: an existing run directory is a
  :class:`~pimbot_rl.trainers.trainer.RunDirExistsError` unless ``resume``/``overwrite``.
* **Launchers are optional extras.** ``hydra/launcher=joblib|submitit_local|submitit_slurm|slurm``
  without the plugin installed is a one-line error that says to install ``pimbot-rl[sweeps]``;
  ``hydra/launcher=ray`` (our own plugin, ``hydra_plugins/pimbot_ray_launcher``) without Ray
  says to install ``pimbot-rl[ray]``.

This module imports neither pandas nor torch at import time.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import socket
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from hydra.errors import CompactHydraException

from pimbot_rl.utils import pid_alive

log = logging.getLogger("pimbot_rl")

CONFIG_DIR = Path(__file__).resolve().parent / "configs"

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
    # our own plugin (hydra_plugins/pimbot_ray_launcher, part of this package) on Ray's task API
    "ray": (("hydra_plugins.pimbot_ray_launcher", "ray"), "Ray (the ray package)", "ray"),
}

#: a "running" run of another host whose status was refreshed this recently is taken as alive
ALIVE_WITHIN_S = 3600.0

_RUN_FILES = ("eval.csv", "checkpoint.pt", "status.json")


class MissingLauncherError(RuntimeError):
    """A Hydra launcher was asked for but its plugin is not installed."""


class SweepJobError(CompactHydraException):
    """One multirun job cannot run; Hydra marks the job failed and prints only this message."""


class JobLostError(SweepJobError):
    """A launcher lost a job without a result (its worker or node died): reported like a failed
    job (one line, exit 1), and re-launching resumes it from its checkpoint."""

    _pimbot_task = True  # a failure of the job, not a usage error of the command


# ----------------------------------------------------------------------------- launchers
def launcher_choice(argv: Sequence[str]) -> str | None:
    """The ``hydra/launcher=NAME`` of a command line, if any (the last one wins, as in Hydra)."""
    name = None
    for arg in argv:
        key, sep, value = arg.lstrip("+").partition("=")
        if sep and key == "hydra/launcher":
            name = value.strip()
    return name


def launcher_available(name: str) -> bool:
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


# ----------------------------------------------------------------------------- in the job
def _hydra_cfg():
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def in_multirun() -> bool:
    """True inside a job of a Hydra multirun (``-m`` or a ``reproduce --launcher`` grid)."""
    from hydra.types import RunMode

    hc = _hydra_cfg()
    return hc is not None and hc.mode == RunMode.MULTIRUN


def default_run_dir_value() -> str:
    """The raw (unresolved) default ``run_dir`` of ``configs/config.yaml``."""
    return str(yaml.safe_load((CONFIG_DIR / "config.yaml").read_text())["run_dir"])


def job_container(cfg) -> dict[str, Any]:
    """The resolved config of this job as a dict; in a multirun, ``run_dir`` defaults to the
    job's Hydra output directory unless it was set explicitly."""
    from omegaconf import OmegaConf

    container = OmegaConf.to_container(cfg, resolve=True)
    hc = _hydra_cfg()
    if hc is not None and in_multirun():
        raw = OmegaConf.to_container(cfg, resolve=False).get("run_dir")
        if raw == default_run_dir_value():
            container["run_dir"] = str(hc.runtime.output_dir)
    return container


def __getattr__(name: str) -> Any:
    # RUN_ONLY_KEYS: the run-only fields, declared once in the config module; looked up on
    # first use, since that module imports torch and this one must not
    if name == "RUN_ONLY_KEYS":
        from pimbot_rl.trainers.config import RUN_ONLY_FIELDS

        return RUN_ONLY_FIELDS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def config_differences(saved: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """Flattened fields that differ between two run configs (dicts, as written), ignoring the
    run-only fields (:data:`pimbot_rl.trainers.config.RUN_ONLY_FIELDS`)."""
    from pimbot_rl.trainers.config import config_differences

    return config_differences(saved, wanted)


def same_config(saved: dict[str, Any], wanted: dict[str, Any]) -> bool:
    """True if two run configs compute the same complete run (only run-only fields may differ)."""
    return not config_differences(saved, wanted)


def _read_config(run_dir: Path) -> dict[str, Any] | None:
    try:
        data = yaml.safe_load((run_dir / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return None
    return data if isinstance(data, dict) else None


def _read_status(run_dir: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((run_dir / "status.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _alive_owner(status: dict[str, Any] | None) -> str | None:
    """Who is still training a run whose status says ``running`` (None if nobody)."""
    if not status or status.get("status") != "running":
        return None
    host, pid = status.get("host"), status.get("pid")
    if host == socket.gethostname():
        if isinstance(pid, int) and pid != os.getpid() and pid_alive(pid):
            return f"process {pid} on this host"
        return None
    updated = status.get("updated_at")
    if isinstance(updated, (int, float)) and time.time() - updated < ALIVE_WITHIN_S:
        return f"process {pid} on {host} (status updated {time.time() - updated:.0f} s ago)"
    return None


def _learning_differences(saved: dict[str, Any], cfg) -> list[str] | None:
    """Fields that make ``saved`` a different learning problem than ``cfg`` (None: unreadable)."""
    from pimbot_rl.trainers.config import ConfigError, TrainConfig

    try:
        old = TrainConfig.from_dict(saved)
    except (ConfigError, TypeError, ValueError):
        return None
    return cfg.learning_differences(old)


def prepare_job(cfg) -> str:
    """Decide what a multirun job does with its run directory; may set ``cfg.resume``.

    Returns ``"new"``, ``"skip"`` (a complete run of the same configuration is there),
    ``"resume"`` (an unfinished run of the same configuration is there), or ``"overwrite"`` /
    ``"resume"`` when asked for explicitly. Raises :class:`SweepJobError` when the directory holds
    a run of another configuration or one that is still being trained.

    Under submitit (SLURM or local) it also turns submitit's pre-timeout signal (USR2, sent
    ``signal_delay_s`` before the time limit) into the trainer's graceful SIGTERM stop: the run
    writes a checkpoint and ``status.json`` says ``interrupted``, so re-launching resumes it.
    """
    stop_gracefully_on_submitit_signal()
    if cfg.overwrite:
        return "overwrite"
    if cfg.resume:
        return "resume"
    run_dir = Path(cfg.run_dir)
    if not any((run_dir / p).exists() for p in _RUN_FILES):
        return "new"
    status, saved = _read_status(run_dir), _read_config(run_dir)
    wanted = cfg.to_dict()
    complete = (
        bool(status) and status.get("status") == "complete" and status.get("episode", 0) >= cfg.episodes
    )
    if saved is not None and complete and same_config(saved, wanted):
        return "skip"
    if saved is not None:
        diff = _learning_differences(saved, cfg)
        if diff is None or diff:
            fields = "unreadable config.yaml" if diff is None else ", ".join(diff[:6])
            raise SweepJobError(
                f"run_dir {run_dir} holds a run of a different configuration ({fields}); it is left "
                "alone. Use another hydra.sweep.dir (or run_dir), or overwrite=true to replace it"
            )
    owner = _alive_owner(status)
    if owner is not None:
        raise SweepJobError(
            f"run_dir {run_dir} is still being trained by {owner}; not starting a second "
            "trainer on it (if that process is gone, pass resume=true to continue the run)"
        )
    cfg.resume = True
    return "resume"


def stop_gracefully_on_submitit_signal() -> None:
    """In a submitit job, forward its preemption/timeout signal to this process as SIGTERM.

    Without it submitit's own handler raises inside the training loop at that signal (with
    ``max_num_timeout=0``) or exits to requeue, and the run loses everything since its last
    checkpoint; the trainer instead stops between iterations and checkpoints.
    """
    import signal

    if os.environ.get("SUBMITIT_EXECUTOR") not in ("slurm", "local"):
        return
    name = os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2")
    sig = getattr(signal, f"SIG{name}", None)
    if sig is None:
        return

    def forward(signum, frame) -> None:
        log.warning("signal %s from submitit: stopping after this iteration (checkpoint)", name)
        os.kill(os.getpid(), signal.SIGTERM)

    try:
        signal.signal(sig, forward)
    except ValueError:  # pragma: no cover - not the main thread
        pass


def skipped(cfg) -> dict[str, Any]:
    """Report a skipped job (in the job's log, which Hydra also shows) and return its result."""
    log.info(
        "skipped: %s already holds a complete run of this configuration (overwrite=true reruns it)",
        cfg.run_dir,
    )
    return {"status": "skipped", "run_dir": str(cfg.run_dir), "wall_s": 0.0}


def job_failed(message: str, run_dir: str | os.PathLike | None = None) -> None:
    """Fail this multirun job with ``message`` (printed at once, so every failing job is seen).

    With ``run_dir`` and no run there yet, ``status.json`` says ``failed`` with the reason, so
    that ``pimbot-rl aggregate`` lists the job as failed instead of as never started.
    """
    import sys

    print(f"pimbot-rl: error: {message}", file=sys.stderr, flush=True)
    if run_dir is not None and not (Path(run_dir) / "status.json").exists():
        from pimbot_rl.trainers.io import write_status

        try:
            write_status(run_dir, status="failed", reason=message)
        except OSError:  # pragma: no cover - best effort
            pass
    raise SweepJobError(message)


def output_dir() -> str | None:
    """This job's Hydra output directory (None outside Hydra)."""
    hc = _hydra_cfg()
    return None if hc is None else str(hc.runtime.output_dir)


def mark_failed(run_dir: str | os.PathLike, err: BaseException) -> None:
    """After an unexpected exception: turn this process's ``running`` status into ``failed``.

    Without it a job that raised inside a reused worker process (joblib) would look ``running``
    (its pid is alive) until the status goes stale.
    """
    from pimbot_rl.trainers.io import read_status, write_status

    status = read_status(run_dir)
    if not status or status.get("status") != "running" or status.get("pid") != os.getpid():
        return
    keep = {k: v for k, v in status.items() if k not in ("status", "updated_at", "reason")}
    try:
        write_status(run_dir, **keep, status="failed", reason=f"{type(err).__name__}: {err}")
    except OSError:  # pragma: no cover - best effort
        pass


# ----------------------------------------------------------------------------- dispatch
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
    explicit list of jobs instead: every job runs :func:`pimbot_rl.cli.train_task` exactly as
    ``pimbot-rl train -m`` does. Returns Hydra's ``JobReturn`` list (in order).
    """
    from hydra import initialize_config_dir
    from hydra._internal.callbacks import Callbacks
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.plugins import Plugins
    from hydra.types import HydraContext, RunMode
    from omegaconf import OmegaConf

    from pimbot_rl.cli import _COMPOSE_LOCK, train_task

    bad = [o for o in hydra_overrides if not o.lstrip("+~").startswith(("hydra.", "hydra/"))]
    if bad:
        raise ValueError(f"not Hydra overrides (they must start with hydra. or hydra/): {bad}")
    require_launcher(launcher_choice(hydra_overrides))
    with (
        _COMPOSE_LOCK,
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
