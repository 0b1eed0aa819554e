"""Ray side of ``hydra/launcher=ray``: one Ray task per job, on any node of the cluster.

* The driver (``pimbot-rl train -m`` or ``reproduce --launcher ray``) composes every job's
  config, as Hydra's other launchers do, and submits it as a task asking for ``num_cpus``
  CPUs; Ray starts it on whichever node has them free.
* A task first moves into the driver's working directory and runs the job with Hydra's
  ``run_job`` there, so relative paths (``hydra.sweep.dir``, ``run_dir``) mean on every node
  what they mean on the submitting machine. That directory, the sweep directory and the code
  must therefore be on storage every node reaches under the same path; a node that lacks
  the directory fails the job with a message that says so.
* What a job does with its run directory (skip a complete run, resume an unfinished one) is
  decided inside the job by :mod:`pimbot_rl.experiments.task`, exactly as with joblib or submitit.
* A job whose task is lost (its node died, its worker was killed) is reported failed with
  :class:`pimbot_rl.experiments.launch.JobLostError` once the other jobs are done; its ``status.json``
  still says ``running``, so ``pimbot-rl aggregate`` lists it as killed (or stale), and
  re-launching resumes it from its last checkpoint.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hydra.core.hydra_config import HydraConfig
from hydra.core.singleton import Singleton
from hydra.core.utils import JobReturn, JobStatus, configure_log, filter_overrides, run_job, setup_globals
from omegaconf import OmegaConf, open_dict

log = logging.getLogger(__name__)


def _run_job(hydra_context, sweep_config, task_function, singleton_state, cwd: str) -> JobReturn:
    """The Ray task: one Hydra job, run in the driver's working directory."""
    from pimbot_rl.experiments.launch import JobLostError

    if not os.path.isdir(cwd):
        import socket

        err = JobLostError(
            f"job #{sweep_config.hydra.job.num}: the submitting directory {cwd} does not exist on "
            f"{socket.gethostname()}; run directories must be on storage every Ray node can reach "
            "under the same path (docs/SWEEPS.md)"
        )
        return _failed(sweep_config, list(sweep_config.hydra.overrides.task), err)
    os.chdir(cwd)
    setup_globals()
    Singleton.set_state(singleton_state)
    HydraConfig.instance().set_config(sweep_config)
    return run_job(
        hydra_context=hydra_context,
        task_function=task_function,
        config=sweep_config,
        job_dir_key="hydra.sweep.dir",
        job_subdir_key="hydra.sweep.subdir",
    )


def _failed(sweep_config, overrides: list[str], err: BaseException) -> JobReturn:
    ret = JobReturn(overrides=overrides, cfg=sweep_config, hydra_cfg=None, task_name="train")
    ret.status = JobStatus.FAILED
    ret._return_value = err
    return ret


def _connect(params: dict[str, Any]) -> bool:
    """``ray.init`` unless this process is already connected; True if it connected here."""
    import ray

    if ray.is_initialized():
        return False
    kwargs = dict(params.get("init") or {})
    kwargs.setdefault("address", params.get("address"))
    log.info("connecting to Ray at %s", kwargs["address"] or os.environ.get("RAY_ADDRESS") or "(local)")
    ray.init(**kwargs)
    return True


def launch(launcher, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> list[JobReturn]:
    import ray
    from ray.exceptions import RayError

    from pimbot_rl.experiments.launch import JobLostError

    config, context = launcher.config, launcher.hydra_context
    assert config is not None and context is not None and launcher.task_function is not None
    params = OmegaConf.to_container(OmegaConf.create(launcher.params), resolve=True)
    setup_globals()
    configure_log(config.hydra.hydra_logging, config.hydra.verbose)
    sweep_dir = Path(str(config.hydra.sweep.dir)).absolute()
    sweep_dir.mkdir(parents=True, exist_ok=True)
    connected_here = _connect(params)
    try:
        options: dict[str, Any] = {"num_cpus": params["num_cpus"], "max_retries": params["max_retries"]}
        if params.get("resources"):
            options["resources"] = dict(params["resources"])
        task = ray.remote(**options)(_run_job)
        log.info(
            "Ray launcher: %d job(s) on %d node(s) (%s CPUs free), sweep dir %s",
            len(job_overrides),
            sum(1 for n in ray.nodes() if n.get("Alive")),
            ray.available_resources().get("CPU", 0),
            sweep_dir,
        )
        state, cwd = Singleton.get_state(), os.getcwd()
        pending: dict[Any, tuple[int, list[str], Any]] = {}
        for i, overrides in enumerate(job_overrides):
            idx = initial_job_idx + i
            log.info("\t#%d : %s", idx, " ".join(filter_overrides(overrides)))
            sweep_config = context.config_loader.load_sweep_config(config, list(overrides))
            with open_dict(sweep_config):
                sweep_config.hydra.job.id = f"ray_{idx}"
                sweep_config.hydra.job.num = idx
                sweep_config.hydra.sweep.dir = str(sweep_dir)  # resolved once, here
            ref = task.remote(context, sweep_config, launcher.task_function, state, cwd)
            pending[ref] = (i, list(overrides), sweep_config)
        returns: list[JobReturn | None] = [None] * len(job_overrides)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i, overrides, sweep_config = pending.pop(ref)
                try:
                    returns[i] = ray.get(ref)
                except RayError as err:  # the task died with its worker or node
                    # Ray's first sentence says what happened (the rest: where to look)
                    text = str(err).strip()
                    reason = text.splitlines()[0].split(". ")[0] if text else type(err).__name__
                    lost = JobLostError(
                        f"job #{initial_job_idx + i} ({' '.join(filter_overrides(overrides))}) was lost: "
                        f"{type(err).__name__}: {reason}; re-launch the sweep to resume it"
                    )
                    log.error("%s", lost)
                    returns[i] = _failed(sweep_config, overrides, lost)
        return [r for r in returns if r is not None]
    finally:
        if connected_here:
            ray.shutdown()
