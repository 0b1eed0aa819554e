"""The experiment pipeline: training jobs and sweeps, the paper grid, aggregation, the report.

* :mod:`~pimbot_rl.experiments.task`: what one ``pimbot-rl train`` job does (``train_task``),
  and what a multirun job does with its run directory;
* :mod:`~pimbot_rl.experiments.launch`: Hydra launchers (joblib, submitit, SLURM, Ray) and
  :func:`~pimbot_rl.experiments.launch.launch`, a list of jobs as one multirun;
* :mod:`~pimbot_rl.experiments.grid` and :mod:`~pimbot_rl.experiments.reproduce`: the paper's
  grid and ``pimbot-rl reproduce``; :mod:`~pimbot_rl.experiments.aggregate`: ``pimbot-rl
  aggregate``; :mod:`~pimbot_rl.experiments.report`, ``convergence``, ``stats``: the report.

The command line (:mod:`pimbot_rl.cli`) parses arguments and calls these; nothing here imports it.
The convergence helpers below are loaded on first use, so that a training job, which imports
this package, does not import pandas.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pimbot_rl.experiments.convergence import (
        convergence_by_seed,
        convergence_episode,
        summarize_convergence,
    )

__all__ = ["convergence_by_seed", "convergence_episode", "summarize_convergence"]


def __getattr__(name: str):
    if name in __all__:
        from pimbot_rl.experiments import convergence

        return getattr(convergence, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
