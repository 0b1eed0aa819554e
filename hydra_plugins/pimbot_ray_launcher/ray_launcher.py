"""The launcher class and its config (``hydra/launcher=ray``); the Ray work is in ``_core``.

This module is imported by Hydra's plugin scan in every ``pimbot-rl train``, so it imports
only Hydra: without Ray installed the launcher is still listed, and selecting it is the
one-line "install pimbot-rl[ray]" error of :func:`pimbot_rl.experiments.launch.require_launcher`.
"""

# no `from __future__ import annotations`: Hydra's plugin scan runs this module before it is in
# sys.modules, where dataclasses would look string annotations up
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Dict, Optional  # noqa: UP035 - OmegaConf's structured configs want these

from hydra.core.config_store import ConfigStore
from hydra.core.utils import JobReturn
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig


@dataclass
class RayLauncherConf:
    """The options of ``hydra/launcher=ray`` (set as ``hydra.launcher.NAME=...``)."""

    _target_: str = "hydra_plugins.pimbot_ray_launcher.ray_launcher.RayLauncher"
    # the cluster: ray.init(address=...); "auto" finds one started on this machine with
    # `ray start`, "HOST:PORT" a head node's GCS; null: $RAY_ADDRESS, else a one-machine Ray
    address: Optional[str] = None  # noqa: UP045
    # CPUs a job asks for (@ray.remote(num_cpus=...)); a job trains with one torch thread
    num_cpus: float = 1
    # custom resources a job asks for, e.g. {"pimbot": 1} to run only on nodes started with
    # `ray start --resources '{"pimbot": 8}'`
    resources: Dict[str, float] = field(default_factory=dict)  # noqa: UP006
    # Ray re-runs a task lost with its node this many times; 0: the job is reported failed and
    # re-launching the sweep resumes it from its checkpoint
    max_retries: int = 0
    # other keyword arguments of ray.init (e.g. log_to_driver: false)
    init: Dict[str, Any] = field(default_factory=dict)  # noqa: UP006


ConfigStore.instance().store(
    group="hydra/launcher", name="ray", node=RayLauncherConf, provider="pimbot_ray_launcher"
)


class RayLauncher(Launcher):
    """Run every job of a multirun as one Ray task (see ``_core.launch``)."""

    def __init__(self, **params: Any) -> None:
        self.params = params
        self.config: Optional[DictConfig] = None  # noqa: UP045
        self.hydra_context: Optional[HydraContext] = None  # noqa: UP045
        self.task_function: Optional[TaskFunction] = None  # noqa: UP045

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        """Keep what Hydra hands the launcher before :meth:`launch`."""
        self.config = config
        self.hydra_context = hydra_context
        self.task_function = task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        """Run every job as one Ray task; returns their results in job order."""
        from . import _core

        return _core.launch(self, job_overrides, initial_job_idx)
