"""The labelled table of runs and its cells: what every table, figure and claim reads.

:func:`label_runs` adds ``room``, ``condition``, ``defence``, ``learner`` and ``variant``
columns to the table of :func:`~pimbot_rl.experiments.aggregate.collect`; a *cell* is the rows
of one (room, condition, defence, variant), one configuration, never a mix of runs. "Final"
values of a seed are the mean over its last :data:`FINAL_EVALS` evaluations.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import pandas as pd

from pimbot_rl.envs.games import Game, game_of
from pimbot_rl.experiments.report.paper import COND_LABELS, ROOM_LABELS

FINAL_EVALS = 5
#: the variant of a condition that is the paper grid's cell (fake incentive: C = 50, the paper's value)
MAIN_VARIANT = {"fake_incentive": "fake_incentive_c50"}
#: the room the defences are run on, the defences (``none`` first) and the attacks they face
DEFENCE_ROOM = "er_2_1"
DEFENCES = ("none", "sanity_bound", "contrast_trust", "outcome_trust")
DEFENCE_VARIANTS = (
    "none",
    "fake_incentive_c50",
    "fake_incentive_c10",
    "scaled_incentive",
    "random_incentive",
    "learned_incentive",
    "learned_policy",
)
#: the learned attacks (docs/SCIENCE.md §4c); their variant is the condition for the preset
#: objective (harm_team) and ``<condition>_<objective>`` for the others
LEARNED = ("learned_incentive", "learned_policy")


def label_runs(table: pd.DataFrame) -> pd.DataFrame:
    """Add ``room``, ``condition``, ``defence``, ``learner`` and ``variant`` columns from the config fields."""
    t = table.copy()
    t["room"] = t["env.name"]
    algo = t.get("algorithm.name", pd.Series("lio", index=t.index))
    t["condition"] = np.where(algo == "pg", "pg", t["manipulation.name"])
    t["defence"] = t.get("defence.name", pd.Series("none", index=t.index)).fillna("none")
    update = t.get("algorithm.incentive_update", pd.Series("own", index=t.index)).fillna("own")
    t["learner"] = np.where(algo == "pg", "pg", update)
    value = t.get("manipulation.value", pd.Series(np.nan, index=t.index))
    t["variant"] = t["condition"]
    fi = (t["condition"] == "fake_incentive") & value.notna()
    if fi.any():
        t.loc[fi, "variant"] = value[fi].map(lambda v: f"fake_incentive_c{float(v):g}")
    objective = t.get("manipulation.objective", pd.Series(np.nan, index=t.index))
    other = t["condition"].isin(LEARNED) & objective.notna() & (objective != "harm_team")
    if other.any():
        t.loc[other, "variant"] = t.loc[other, "condition"] + "_" + objective[other].astype(str)
    return t


def optimum(room_cfg: pd.Series) -> float:
    """The optimum collective return of the room of one row of the table (:meth:`Game.optimum`)."""
    return game_of(room_cfg["env.kind"]).optimum(
        int(room_cfg["env.n_agents"]), int(room_cfg["env.min_at_lever"])
    )


def room_game(t: pd.DataFrame, room: str) -> Game:
    """The game that ``room`` plays (the env kind of its runs in ``t``)."""
    return game_of(t.loc[t["room"] == room, "env.kind"].iloc[0])


def final_per_seed(df: pd.DataFrame, n_last: int = FINAL_EVALS) -> pd.DataFrame:
    """Per seed, the mean of every numeric column over its last ``n_last`` evaluations."""
    rows = []
    for seed, g in df.groupby("seed"):
        g = g.sort_values("episode").tail(n_last)
        rows.append(g.select_dtypes("number").mean().rename(seed))
    return pd.DataFrame(rows)


def select_cell(
    t: pd.DataFrame, room: str, condition: str, defence: str = "none", variant: str | None = None
) -> pd.DataFrame:
    """The rows of one (room, condition, defence) cell — one configuration, never a mix of runs."""
    variant = variant or MAIN_VARIANT.get(condition, condition)
    sel = (t["room"] == room) & (t["condition"] == condition) & (t["defence"] == defence)
    return t[sel & (t["variant"] == variant)]


def rooms_of(t: pd.DataFrame) -> list[str]:
    """The rooms of ``t``, in report order."""
    return [r for r in ROOM_LABELS if r in set(t["room"])]


def conditions_of(t: pd.DataFrame) -> list[str]:
    """The conditions of ``t``, in report order."""
    return [c for c in COND_LABELS if c in set(t["condition"])]


def room_cells(main: pd.DataFrame, room: str) -> Iterator[tuple[str, pd.DataFrame]]:
    """``(condition, rows)`` of every grid cell of ``room`` in the undefended runs ``main``, in report order.

    A condition whose runs are all of another variant than the grid's cell (fake incentive only
    at C = 10) has no cell here.
    """
    for cond in conditions_of(main[main["room"] == room]):
        df = select_cell(main, room, cond)
        if not df.empty:
            yield cond, df


def main_cells(
    t: pd.DataFrame, rooms: Sequence[str] | None = None
) -> Iterator[tuple[str, str, pd.DataFrame]]:
    """``(room, condition, final per-seed table)`` of every undefended cell, in report order (:func:`room_cells`)."""
    main = t[t["defence"] == "none"]
    if rooms is not None:
        main = main[main["room"].isin(rooms)]
    for room in rooms_of(main):
        for cond, df in room_cells(main, room):
            yield room, cond, final_per_seed(df)


def defences_of(t: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """The runs on the defence room and the defences among them (``none`` first)."""
    d = t[t["room"] == DEFENCE_ROOM]
    return d, [x for x in DEFENCES if x in set(d["defence"])]


def agent_cols(df: pd.DataFrame, prefix: str) -> list[str]:
    """The per-agent columns ``<prefix><i>`` of ``df``, by agent index."""
    return sorted(
        (c for c in df.columns if c.startswith(prefix) and c[len(prefix) :].isdigit()),
        key=lambda c: int(c[len(prefix) :]),
    )


def for_learner(t: pd.DataFrame, update: str) -> pd.DataFrame:
    """The runs of one LIO learner, and the PG baseline (no incentives: the same for every learner)."""
    return t[(t["learner"] == update) | (t["learner"] == "pg")]


def n_seeds_of(t: pd.DataFrame) -> int:
    """Seeds per run of a labelled table (the most any LIO run has)."""
    lio = t[t["learner"] != "pg"]
    lio = lio if not lio.empty else t
    return int(lio.groupby("run_dir")["seed"].nunique().max()) if not lio.empty else 0


# ----------------------------------------------------------------------------- Markdown text
def md_header(*columns: str) -> list[str]:
    """The first two lines of a Markdown table.

    Examples:
        >>> md_header("room", "success")
        ['| room | success |', '|---|---|']
    """
    return [md_row(*columns), "|" + "---|" * len(columns)]


def md_row(*cells: object) -> str:
    """One row of a Markdown table."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def fmt(x: float, digits: int = 2) -> str:
    """``x`` with ``digits`` decimals; ``n/a`` for None or NaN."""
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def kep(episodes: float) -> str:
    """A median convergence episode in thousands; NaN (no seed converged) reads "none converged"."""
    if episodes is None or math.isnan(episodes):
        return "none converged"
    return "∞ (most seeds never converged)" if math.isinf(episodes) else f"{episodes / 1e3:.1f}k"
