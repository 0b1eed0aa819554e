"""What ``hydra/launcher=packed`` does with a multirun.

1. Every job's config is composed as Hydra's other launchers compose it, with its output
   directory (the default ``run_dir``). What a job does with its run directory is decided as
   for any multirun job (:func:`pimbot_rl.experiments.task.prepare_job`): a complete run of
   the same configuration is skipped, an unfinished one resumes, another configuration is an
   error of that job. The ``.hydra/`` files are written as ``run_job`` writes them, once the
   job is accepted (a refused job's directory is left as it was).
2. The jobs left are trained in packs, ``n_workers`` packs at a time, one process each: the
   packs recorded in ``SWEEP_DIR/packs/plan.json`` at the sweep's first launch, so that a
   re-launch after a kill trains every job in the same batch as before
   (:func:`pimbot_rl.experiments.packing.run_packs`); new jobs are grouped
   (:func:`~pimbot_rl.experiments.packing.plan_packs`: same room, learner, schedule and resume
   episode; condition, seeds, and the run-only fields may differ). A job that cannot pack
   trains alone, in a pack of one.
3. Each job gets its own ``JobReturn``: completed with the usual result, or failed with a
   one-line reason (Hydra reports failures once every job has run; the command exits 1).
"""

from __future__ import annotations

import copy
import logging
import os
from collections.abc import Sequence
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import (
    JobReturn,
    JobStatus,
    configure_log,
    filter_overrides,
    setup_globals,
)
from omegaconf import OmegaConf, open_dict, read_write

log = logging.getLogger(__name__)


def _job_config(context, config, overrides: Sequence[str], idx: int, sweep_dir: Path):
    """The job's composed config with its output directory set (as ``hydra.core.utils.run_job``)."""
    sweep_config = context.config_loader.load_sweep_config(config, list(overrides))
    with open_dict(sweep_config):
        sweep_config.hydra.job.id = f"packed_{idx}"
        sweep_config.hydra.job.num = idx
        sweep_config.hydra.sweep.dir = str(sweep_dir)
    HydraConfig.instance().set_config(sweep_config)
    out = Path(str(sweep_config.hydra.sweep.dir)) / str(sweep_config.hydra.sweep.subdir)
    with read_write(sweep_config.hydra.runtime), open_dict(sweep_config.hydra.runtime):
        sweep_config.hydra.runtime.output_dir = str(out.absolute())
    HydraConfig.instance().set_config(sweep_config)
    task_cfg = copy.deepcopy(sweep_config)
    with read_write(task_cfg), open_dict(task_cfg):
        del task_cfg["hydra"]
    out.mkdir(parents=True, exist_ok=True)
    return sweep_config, task_cfg, out


def _record(task_cfg, sweep_config, overrides: Sequence[str], out: Path) -> None:
    from pimbot_rl.experiments.task import record_hydra_files

    record_hydra_files(task_cfg, OmegaConf.create({"hydra": sweep_config.hydra}), list(overrides), out)


def _failure(message: str):
    """The exception of a failed job: a failure of the job (exit 1), not a usage error of the command."""
    from pimbot_rl.experiments import task

    err = task.SweepJobError(message)
    err._pimbot_task = True  # type: ignore[attr-defined]
    return err


def _ret(sweep_config, overrides: Sequence[str], status: JobStatus, value) -> JobReturn:
    ret = JobReturn(overrides=list(overrides), cfg=sweep_config, hydra_cfg=None, task_name="train")
    ret.status = status
    ret._return_value = value
    return ret


def launch(launcher, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> list[JobReturn]:
    from pimbot_rl.config.schema import ConfigError, TrainConfig
    from pimbot_rl.experiments import task
    from pimbot_rl.experiments.packing import PlanError, run_packs

    config, context = launcher.config, launcher.hydra_context
    assert config is not None and context is not None
    params = OmegaConf.to_container(OmegaConf.create(launcher.params), resolve=True)
    for name, value in (("n_workers", params.get("n_workers")), ("max_rows", params.get("max_rows"))):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(
                f"hydra.launcher.{name}: expected a positive integer"
                + (" or null (one per core)" if name == "n_workers" else "")
                + f", got {value!r}"
            )
    setup_globals()
    configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    sweep_dir = Path(str(config.hydra.sweep.dir)).absolute()
    sweep_dir.mkdir(parents=True, exist_ok=True)
    returns: list[JobReturn | None] = [None] * len(job_overrides)
    pending: dict[str, tuple[int, list[str], object, TrainConfig]] = {}
    for i, overrides in enumerate(job_overrides):
        idx = initial_job_idx + i
        log.info("\t#%d : %s", idx, " ".join(filter_overrides(overrides)))
        sweep_config, task_cfg, out = _job_config(context, config, overrides, idx, sweep_dir)
        try:
            container = task.job_container(task_cfg)
            cfg = TrainConfig.from_dict(container).validate()
            if task.prepare_job(cfg) == "skip":
                returns[i] = _ret(sweep_config, overrides, JobStatus.COMPLETED, task.skipped(cfg))
                continue
        except (ConfigError, ValueError, task.SweepJobError) as err:
            message = str(err)
            print(f"pimbot-rl: error: {message}", flush=True)
            if not isinstance(err, task.SweepJobError) and not task.holds_run(out):
                _record(task_cfg, sweep_config, overrides, out)  # listed as a job that never trained
            returns[i] = _ret(sweep_config, overrides, JobStatus.FAILED, _failure(message))
            continue
        _record(task_cfg, sweep_config, overrides, out)
        cfg = TrainConfig.from_dict({**cfg.to_dict(), "threads": 1})
        pending[str(cfg.run_dir)] = (i, list(overrides), sweep_config, cfg)
    if pending:
        try:
            done = run_packs(
                [c for *_, c in pending.values()],
                sweep_dir / "packs",
                workers=params.get("n_workers") or os.cpu_count() or 1,
                max_rows=int(params.get("max_rows") or 200),
                echo=log.info,
            )
        except PlanError as err:
            done = {run_dir: {"status": "failed", "error": str(err)} for run_dir in pending}
        for run_dir, (i, overrides, sweep_config, _cfg) in pending.items():
            r = done.get(run_dir, {"status": "failed", "error": "the pack did not report this job"})
            if r["status"] == "complete":
                value = {"status": "complete", "run_dir": run_dir, "wall_s": r.get("wall_s", 0.0)}
                returns[i] = _ret(sweep_config, overrides, JobStatus.COMPLETED, value)
            else:
                err = _failure(f"{run_dir}: {r.get('error', 'failed')}")
                print(f"pimbot-rl: error: {err}", flush=True)
                returns[i] = _ret(sweep_config, overrides, JobStatus.FAILED, err)
    return [r for r in returns if r is not None]
