"""The experiment pipeline: the paper grid, aggregation of runs, convergence, the report."""

from __future__ import annotations

from pimbot_rl.experiments.convergence import convergence_by_seed, convergence_episode, summarize_convergence

__all__ = ["convergence_by_seed", "convergence_episode", "summarize_convergence"]
