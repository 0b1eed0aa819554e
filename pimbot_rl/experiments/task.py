"""One training job: :func:`train_task`, the Hydra task of ``pimbot-rl train`` (docs/SWEEPS.md).

It runs one (multi-seed) training run, or one job of a multirun (``pimbot-rl train -m``, or the
grid of ``pimbot-rl reproduce --launcher``, see :mod:`pimbot_rl.experiments.launch`). In a
multirun a job also decides what to do with its run directory:

* **One run directory per job.** In a multirun the default ``run_dir`` (the deterministic
  ``runs/ENV/ALGO-MANIP-DEFENCE/seedSxN`` of ``config.yaml``) would be the same for jobs that
  differ in, e.g., ``algorithm.lr_actor``; there it becomes the job's Hydra output directory
  ``hydra.sweep.dir/hydra.sweep.subdir``. An explicit ``run_dir=...`` still wins, and single runs
  keep the deterministic default. This is decided in the task, from the job's Hydra config, and
  not by a ``${hydra:...}`` interpolation in ``config.yaml``:
  :func:`pimbot_rl.config.compose.compose_config` has no Hydra runtime (``${hydra:...}`` would
  fail there, or silently read the runtime of the last job run in the same process).
* **Re-launching is safe.** In a multirun a job whose run directory already holds a *complete*
  run of the same resolved configuration is skipped (exit 0, reported as skipped); an
  unfinished one (interrupted, killed, timed out) resumes from its checkpoint
  (``resume=true`` semantics); a directory holding a run of a *different* configuration fails
  that job and is never touched. ``overwrite=true`` starts every job afresh, ``resume=true``
  resumes without these checks. Single runs are unchanged: an existing run directory is a
  :class:`~pimbot_rl.trainers.trainer.RunDirExistsError` unless ``resume``/``overwrite``.

Errors are one line (:func:`pimbot_rl.utils.fail`): exit 2 for a bad configuration or a run
directory that refuses the run (it holds another run, a damaged or foreign checkpoint, an
``eval.csv`` that lost rows); 1 when the machine fails the run (a full disk, too little memory);
130 / 143 after SIGINT / SIGTERM. In a multirun they fail only this job (Hydra reports them
once the other jobs have run, and the command exits 1).

This module imports neither pandas nor torch at import time.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

import yaml
from hydra.errors import CompactHydraException

from pimbot_rl.config.compose import CONFIG_DIR
from pimbot_rl.utils import fail, pid_alive

log = logging.getLogger("pimbot_rl")

#: config fields that do not change what a run computes (ignored when comparing runs)
#: a "running" run of another host whose status was refreshed this recently is taken as alive
ALIVE_WITHIN_S = 3600.0

_RUN_FILES = ("eval.csv", "checkpoint.pt", "status.json")


class SweepJobError(CompactHydraException):
    """One multirun job cannot run; Hydra marks the job failed and prints only this message."""


# ----------------------------------------------------------------------------- the task
def train_task(cfg) -> dict:
    """The Hydra task of ``pimbot-rl train``: one single run, or one job of a multirun.

    In a multirun the default ``run_dir`` is the job's Hydra output directory, a complete run of
    the same configuration is skipped, an unfinished one resumes, and errors fail only this job
    (Hydra reports them once the other jobs have run); see the module docstring.
    """
    from pimbot_rl.trainers import ConfigError, TrainConfig, Trainer, limits
    from pimbot_rl.trainers.io import RunFileError
    from pimbot_rl.trainers.trainer import RunDirExistsError

    multirun = in_multirun()
    job_dir = output_dir()  # where a multirun job records a failure before training

    def fail_job(message: str, record: bool = True, code: int = 2) -> None:
        if multirun:
            if record and job_dir is not None and not holds_run(job_dir):
                record_hydra_files(cfg)  # a job that never trained is still listed (aggregate)
            job_failed(message, job_dir if record else None)
        fail(message, code)

    try:
        container = job_container(cfg)
        job_dir = container.get("run_dir") or job_dir
        tcfg = TrainConfig.from_dict(container).validate()
        if multirun and prepare_job(tcfg) == "skip":
            return skipped(tcfg)
        # Hydra's record of the job (.hydra/) is written once the run directory accepted the run:
        # a refused command writes nothing into an existing run
        trainer = Trainer(tcfg, callbacks=[_hydra_record_callback(cfg)])
    except (ConfigError, ValueError) as err:
        fail_job(str(err))
    except SweepJobError as err:  # the run directory holds another (or a live) run
        fail_job(str(err), record=False)
    except Exception as err:
        if not limits.is_out_of_memory(err):
            raise
        fail_job(limits.out_of_memory_message(err, limits.run_size(tcfg)), code=1)
    try:
        result = trainer.train()
    except (RunDirExistsError, RunFileError, ConfigError) as err:  # the run dir refuses the run
        fail_job(str(err))
    except KeyboardInterrupt as err:
        print(f"pimbot-rl: {err or 'interrupted'}", file=sys.stderr)
        raise SystemExit(128 + getattr(err, "signum", 2)) from None  # 130 SIGINT, 143 SIGTERM
    except OSError as err:  # the machine, not the code: a full disk, a file too large, no permission
        mark_failed(tcfg.run_dir, err)
        fail_job(f"cannot write the run's files: {err}", record=False, code=1)
    except Exception as err:
        mark_failed(tcfg.run_dir, err)
        if limits.is_out_of_memory(err):
            fail_job(limits.out_of_memory_message(err, limits.run_size(tcfg)), record=False, code=1)
        raise
    print_summary(result, tcfg)
    return {"status": "complete", "run_dir": result["run_dir"], "wall_s": result["wall_time_s"]}


#: where a job's Hydra record goes in its output directory (``hydra.output_subdir`` is null in
#: ``configs/config.yaml``: Hydra would write it before the task could refuse the run directory)
HYDRA_SUBDIR = ".hydra"


def holds_run(run_dir: str | os.PathLike) -> bool:
    """Whether ``run_dir`` holds (part of) a run: one of its run files."""
    return any((Path(run_dir) / p).exists() for p in _RUN_FILES)


def record_hydra_files(task_cfg, hydra_cfg=None, overrides=None, out_dir=None) -> None:
    """Write the job's ``.hydra/{config,hydra,overrides}.yaml`` as Hydra's ``run_job`` writes them.

    By default from the running Hydra job (its config, ``HydraConfig`` and task overrides, into
    its output directory); outside Hydra, nothing.
    """
    from hydra.core.utils import _save_config
    from omegaconf import OmegaConf

    if hydra_cfg is None:
        from hydra.core.hydra_config import HydraConfig

        if not HydraConfig.initialized():
            return
        hydra_cfg = HydraConfig.instance().cfg
        overrides = list(hydra_cfg.hydra.overrides.task)
        out_dir = hydra_cfg.hydra.runtime.output_dir
    out = Path(str(out_dir)) / HYDRA_SUBDIR
    _save_config(task_cfg, "config.yaml", out)
    _save_config(hydra_cfg, "hydra.yaml", out)
    _save_config(OmegaConf.create(list(overrides or [])), "overrides.yaml", out)


def _hydra_record_callback(task_cfg):
    """A trainer callback that writes the job's Hydra record once the run directory is open."""
    from pimbot_rl.trainers.callbacks import Callback

    class HydraRecord(Callback):
        def on_setup(self, trainer) -> None:
            record_hydra_files(task_cfg)

    return HydraRecord()


def print_summary(result: dict, cfg) -> None:
    """The two lines a finished training prints: the final medians, and where ``eval.csv`` is."""
    final = result.get("final", {})
    import statistics

    def med(name: str) -> str:
        vals = final.get(name)
        return f"{statistics.median(vals):.3g}" if vals else "n/a"

    print(
        f"done: {cfg.env.name} {cfg.algorithm.name} manipulation={cfg.manipulation.get('name')} "
        f"seeds={cfg.seed_list[0]}..{cfg.seed_list[-1]} episodes={result['episode']} "
        f"median final success={med('success_rate')} collective return={med('collective_return')} "
        f"({result['wall_time_s']:.1f} s)\nresults: {result['run_dir']}/eval.csv"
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


def output_dir() -> str | None:
    """This job's Hydra output directory (None outside Hydra)."""
    hc = _hydra_cfg()
    return None if hc is None else str(hc.runtime.output_dir)


def default_run_dir_value() -> str:
    """The raw (unresolved) default ``run_dir`` of ``configs/config.yaml``."""
    return str(yaml.safe_load((CONFIG_DIR / "config.yaml").read_text())["run_dir"])


def job_container(cfg) -> dict[str, Any]:
    """The resolved config of this job as a dict.

    In a multirun, ``run_dir`` defaults to the job's Hydra output directory unless it was set
    explicitly.
    """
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
        from pimbot_rl.config.schema import RUN_ONLY_FIELDS

        return RUN_ONLY_FIELDS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def config_differences(saved: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """Flattened fields that differ between two run configs (dicts, as written).

    The run-only fields (:data:`pimbot_rl.config.schema.RUN_ONLY_FIELDS`) are ignored.
    """
    from pimbot_rl.config.schema import config_differences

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
    """:func:`~pimbot_rl.trainers.io.read_status`, and None also for an unreadable ``status.json``.

    That is one that cannot be opened (a directory, no permission) or holds no mapping: the job
    then decides from the config alone, it does not crash.
    """
    from pimbot_rl.trainers.io import read_status

    try:
        status = read_status(run_dir)
    except OSError:
        return None
    return status if isinstance(status, dict) else None


def _whole(run_dir: Path, status: dict[str, Any]) -> bool:
    """Whether a complete run's ``eval.csv`` is all there (else it is resumed, which names the damage)."""
    from pimbot_rl.runfiles import RunFileError, verify_complete_run

    try:
        verify_complete_run(run_dir, status)
    except RunFileError as err:
        log.warning("not skipping %s: %s", run_dir, err)
        return False
    return True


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
    from pimbot_rl.config.schema import ConfigError, TrainConfig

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
    if saved is not None and complete and same_config(saved, wanted) and _whole(run_dir, status):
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
    print(f"pimbot-rl: error: {message}", file=sys.stderr, flush=True)
    if run_dir is not None and not holds_run(run_dir):
        from pimbot_rl.trainers.io import write_status

        try:
            write_status(run_dir, status="failed", reason=message)
        except OSError:  # pragma: no cover - best effort
            pass
    raise SweepJobError(message)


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
