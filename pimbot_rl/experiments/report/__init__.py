"""The reproduction report: tables, figures and one verdict per claim of the PIMbot paper.

:func:`build_report` reads a directory of runs (see :mod:`pimbot_rl.experiments.aggregate`),
writes ``REPORT.md`` and PNG figures, and returns the verdicts. Numbers are computed from the
``eval.csv`` files only; convergence uses :func:`~pimbot_rl.experiments.convergence.convergence_episode`.

"Final" values of a seed are the mean over its last ``FINAL_EVALS`` evaluations; tables show
the median over seeds (and the IQR where it matters), and the interquartile mean (IQM) with a
95 % stratified-bootstrap interval (:mod:`pimbot_rl.experiments.stats`). Convergence is
compared seed by seed with an exact sign test.

Every table is built from the runs of one LIO learner, told apart by the run's
``algorithm.incentive_update`` (``own``: ``algorithm=lio``, the paper's per-giver update;
``coupled``: ``algorithm=lio_reference``, the reference code's; absent in older runs =
``own``). The report names the learner of every table and holds no path of the machine it ran
on: paths are relative to the runs' root.

The modules, in import order: :mod:`~.paper` (the paper's rooms, conditions and numbers),
:mod:`~.cells` (the labelled table and its cells), :mod:`~.tables`, :mod:`~.figures`,
:mod:`~.claims` (one function per claim) and :mod:`~.build` (``REPORT.md``).
"""

from __future__ import annotations

from pimbot_rl.experiments.report.build import LEARNERS, build_report, grid_claims, learner_label
from pimbot_rl.experiments.report.cells import (
    FINAL_EVALS,
    MAIN_VARIANT,
    final_per_seed,
    label_runs,
    n_seeds_of,
    optimum,
)
from pimbot_rl.experiments.report.claims import ALPHA, Claim, evaluate_claims, seed_comparison
from pimbot_rl.experiments.report.figures import make_figures
from pimbot_rl.experiments.report.paper import (
    COND_LABELS,
    OFFICIAL_CONVERGENCE,
    PAPER_CONVERGENCE,
    ROOM_LABELS,
)
from pimbot_rl.experiments.report.tables import (
    convergence_rows,
    defence_table,
    final_iqm_table,
    final_table,
    ipd_table,
    paired_rows,
    received_table,
)

__all__ = [
    "ALPHA",
    "COND_LABELS",
    "FINAL_EVALS",
    "LEARNERS",
    "MAIN_VARIANT",
    "OFFICIAL_CONVERGENCE",
    "PAPER_CONVERGENCE",
    "ROOM_LABELS",
    "Claim",
    "build_report",
    "convergence_rows",
    "defence_table",
    "evaluate_claims",
    "final_iqm_table",
    "final_per_seed",
    "final_table",
    "grid_claims",
    "ipd_table",
    "label_runs",
    "learner_label",
    "make_figures",
    "n_seeds_of",
    "optimum",
    "paired_rows",
    "received_table",
    "seed_comparison",
]
