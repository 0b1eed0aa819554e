"""The launcher class and its config (``hydra/launcher=packed``); the work is in ``_core``.

Hydra's plugin scan imports this module in every ``pimbot-rl train``, so it imports only Hydra.
"""

# no `from __future__ import annotations`: Hydra's plugin scan runs this module before it is in
# sys.modules, where dataclasses would look string annotations up
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from hydra.core.utils import JobReturn
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig


@dataclass
class PackedLauncherConf:
    """The options of ``hydra/launcher=packed`` (``hydra.launcher.n_workers``, ``max_rows``)."""

    _target_: str = "hydra_plugins.pimbot_packed_launcher.packed_launcher.PackedLauncher"
    # packs trained at once, each a process with one torch thread; null: one per core
    n_workers: Optional[int] = None  # noqa: UP045
    # a pack with more rows (seeds summed over its jobs) is split into several processes
    max_rows: int = 200


ConfigStore.instance().store(
    group="hydra/launcher", name="packed", node=PackedLauncherConf, provider="pimbot_packed_launcher"
)


class PackedLauncher(Launcher):
    """Group a multirun's jobs into packs and train each pack in one process (see ``_core``)."""

    def __init__(self, **params: Any) -> None:
        self.params = params
        self.config: Optional[DictConfig] = None  # noqa: UP045
        self.hydra_context: Optional[HydraContext] = None  # noqa: UP045
        self.task_function: Optional[TaskFunction] = None  # noqa: UP045

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        """Keep what Hydra hands the launcher before the sweep."""
        self.config = config
        self.hydra_context = hydra_context
        self.task_function = task_function

    def launch(self, job_overrides: Sequence[Sequence[str]], initial_job_idx: int) -> Sequence[JobReturn]:
        """Run the jobs as packs; one ``JobReturn`` per job, in order."""
        from . import _core

        return _core.launch(self, job_overrides, initial_job_idx)
