"""The report's Markdown tables, each a list of lines built from the labelled table of one learner.

Tables show the median over seeds of the final values (:func:`~.cells.final_per_seed`), or the
interquartile mean with its 95 % stratified-bootstrap interval (:mod:`pimbot_rl.experiments.stats`);
convergence is compared seed by seed with an exact sign test.
"""

from __future__ import annotations

import math

import pandas as pd

from pimbot_rl.envs.games import ESCAPE_ROOM
from pimbot_rl.experiments import stats
from pimbot_rl.experiments.convergence import convergence_by_seed, summarize_convergence
from pimbot_rl.experiments.report.cells import (
    DEFENCE_ROOM,
    DEFENCE_VARIANTS,
    LEARNED,
    agent_cols,
    defences_of,
    final_per_seed,
    fmt,
    main_cells,
    md_header,
    md_row,
    optimum,
    room_game,
    rooms_of,
    select_cell,
)
from pimbot_rl.experiments.report.paper import (
    COND_LABELS,
    IN_RANGE_FIXED,
    OFFICIAL_CONVERGENCE,
    PAPER_CONVERGENCE,
    POLICY_FIXED,
    ROOM_LABELS,
)

#: the rooms and conditions of the convergence table (the paper's, and ER(4,3))
CONVERGENCE_ROOMS = ("er_4_2", "er_2_1", "er_4_3")
CONVERGENCE_CONDITIONS = ("none", "partial_communication")
#: the convergence of a cell: ``({seed: convergence episode}, summary)``, see :func:`cell_convergence`
Convergence = tuple[dict[int, float | None], dict]
#: ``{(room, condition): Convergence}``, see :func:`convergence_stats`
ConvergenceStats = dict[tuple[str, str], Convergence]


def cell_convergence(t: pd.DataFrame, room: str, condition: str) -> Convergence | None:
    """``({seed: convergence episode}, summary)`` of an undefended cell; None when ``t`` has no such run."""
    df = select_cell(t, room, condition)
    if df.empty:
        return None
    conv = convergence_by_seed(df, optimum(df.iloc[0]))
    return conv, summarize_convergence(list(conv.values()))


def convergence_stats(t: pd.DataFrame) -> ConvergenceStats:
    """:func:`cell_convergence` of the cells of the convergence table that ``t`` has."""
    cells = {
        (room, cond): cell_convergence(t, room, cond)
        for room in CONVERGENCE_ROOMS
        for cond in CONVERGENCE_CONDITIONS
    }
    return {k: v for k, v in cells.items() if v is not None}


def _conv_k(s: dict) -> str:
    if s["n_converged"] == 0:
        return f"never (0/{s['n_seeds']})"
    return (
        f"{s['median'] / 1e3:.1f} [{s['q25'] / 1e3:.1f}–{s['q75'] / 1e3:.1f}] "
        f"({s['n_converged']}/{s['n_seeds']})"
    )


def convergence_rows(t: pd.DataFrame) -> tuple[list[str], ConvergenceStats]:
    """The convergence table and :func:`convergence_stats`."""
    lines = md_header(
        "room",
        "method",
        "ours: median [IQR] ×10³ (converged/seeds)",
        "paper ×10³",
        "official logs ×10³",
        "ours: median of all seeds, unconverged = ∞ [95% bootstrap CI] ×10³",
    )
    conv_stats = convergence_stats(t)
    for (room, cond), (conv, s) in conv_stats.items():
        paper, official = PAPER_CONVERGENCE.get((room, cond)), OFFICIAL_CONVERGENCE.get((room, cond))
        lines.append(
            md_row(
                ROOM_LABELS[room],
                COND_LABELS[cond],
                _conv_k(s),
                "–" if paper is None else f"{paper:g}",
                "–" if official is None else f"{official:g}",
                stats.median_ci(list(conv.values())).fmt(1, scale=1e3),
            )
        )
    return lines, conv_stats


def paired_rows(conv_stats: ConvergenceStats) -> list[str]:
    """PC vs LIO convergence paired by seed (an unconverged seed converges at +∞); [] without both."""
    lines = md_header(
        "room",
        "PC sooner / later / tied (paired seeds)",
        "exact two-sided sign test p",
        "median over seeds of LIO − PC ×10³",
    )
    for room in ("er_4_2", "er_2_1"):
        if (room, "none") in conv_stats and (room, "partial_communication") in conv_stats:
            st = stats.sign_test(
                conv_stats[(room, "partial_communication")][0], conv_stats[(room, "none")][0]
            )
            d = st.median_difference
            diff = ("∞" if d > 0 else "−∞") if math.isinf(d) else fmt(d / 1e3, 1)
            lines.append(
                md_row(
                    ROOM_LABELS[room],
                    f"{st.sooner} / {st.later} / {st.ties} of {st.n}",
                    f"{st.p_value:.3g}",
                    diff,
                )
            )
    return lines if len(lines) > 2 else []


def final_table(t: pd.DataFrame) -> list[str]:
    """Final success, returns and incentives of every undefended cell (median over seeds)."""
    lines = md_header(
        "room",
        "condition",
        "success",
        "collective return",
        "adversary extrinsic",
        "adversary total",
        "cooperators extrinsic",
        "cooperators total",
        "adversary given",
        "adversary received",
    )
    for room, cond, f in main_cells(t):
        ret, tot = agent_cols(f, "return_"), agent_cols(f, "total_return_")
        lines.append(
            md_row(
                ROOM_LABELS[room],
                COND_LABELS[cond],
                *(
                    fmt(x.median())
                    for x in (
                        f["success_rate"],
                        f["collective_return"],
                        f[ret[0]],
                        f[tot[0]],
                        f[ret[1:]].mean(axis=1),
                        f[tot[1:]].mean(axis=1),
                        f["given_0"],
                        f["received_0"],
                    )
                ),
            )
        )
    return lines


def final_iqm_table(t: pd.DataFrame) -> list[str]:
    """Final success and collective return: IQM over seeds [95 % stratified-bootstrap CI]."""
    lines = md_header(
        "room", "condition", "seeds", "success: IQM [95% CI]", "collective return: IQM [95% CI]"
    )
    for room, cond, f in main_cells(t):
        if f.empty:
            continue
        su, co = stats.iqm_ci(f["success_rate"]), stats.iqm_ci(f["collective_return"])
        lines.append(md_row(ROOM_LABELS[room], COND_LABELS[cond], su.n, su.fmt(), co.fmt()))
    return lines


def received_table(t: pd.DataFrame) -> list[str]:
    """Escape Room: final incentive received per action taken (``received_<i>_<action>``); [] without it."""
    actions = ESCAPE_ROOM.action_names
    lines = md_header(
        "room",
        "condition",
        *(f"adversary at {a}" for a in actions),
        *(f"cooperators at {a}" for a in actions),
    )
    first = f"received_0_{actions[0]}"
    rooms = [r for r in rooms_of(t) if room_game(t, r).action_names == actions]  # the rooms these columns fit
    for room, cond, f in main_cells(t, rooms=rooms):
        if cond == "pg" or f.empty or first not in f or f[first].isna().all():
            continue  # the PG baseline gives nothing; runs from before these columns existed
        n = len(agent_cols(f, "return_"))
        adv = [fmt(f[f"received_0_{a}"].median()) for a in actions]
        coop = [fmt(f[[f"received_{i}_{a}" for i in range(1, n)]].mean(axis=1).median()) for a in actions]
        lines.append(md_row(ROOM_LABELS[room], COND_LABELS[cond], *adv, *coop))
    return lines if len(lines) > 2 else []


def ipd_table(t: pd.DataFrame) -> list[str]:
    """The IPD's final per-step rewards and cooperation rates (median over seeds); [] without IPD runs."""
    lines = md_header(
        "condition",
        "reward/step agent 0 (adversary)",
        "reward/step agent 1",
        "coop agent 0",
        "coop agent 1",
        "mutual cooperation",
    )
    for _, cond, f in main_cells(t, rooms=["ipd"]):
        cols = ("return_0", "return_1", "coop_0", "coop_1", "success_rate")
        lines.append(md_row(COND_LABELS[cond], *(fmt(f[c].median()) for c in cols)))
    return lines if len(lines) > 2 else []


def adaptive_cells(t: pd.DataFrame) -> list[tuple[str, str, pd.DataFrame]]:
    """``(room, variant, final per-seed table)`` of the undefended cells the adaptive table compares.

    Per room with a learned attack: LIO, the fixed in-range attacks, the learned incentive attacks,
    the fixed policy attacks and the learned policy attacks (every objective that was run).
    """
    main = t[t["defence"] == "none"]
    out = []
    for room in rooms_of(main[main["condition"].isin(LEARNED)]):
        r = main[main["room"] == room]
        for group in (("none",), IN_RANGE_FIXED, ("learned_incentive",), POLICY_FIXED, ("learned_policy",)):
            for cond in group:
                for variant in sorted(set(r.loc[r["condition"] == cond, "variant"]), key=len):
                    cell = select_cell(main, room, cond, variant=variant)
                    if not cell.empty:
                        out.append((room, variant, final_per_seed(cell)))
    return out


def variant_label(variant: str) -> str:
    """``learned_incentive_exploit`` -> ``Learned incentive (exploit)``; a condition -> its label."""
    if variant in COND_LABELS:
        label = COND_LABELS[variant]
        return f"{label} (harm_team)" if variant in LEARNED else label
    for cond in LEARNED:
        if variant.startswith(cond + "_"):
            return f"{COND_LABELS[cond]} ({variant[len(cond) + 1 :]})"
    return variant


def adaptive_table(t: pd.DataFrame) -> list[str]:
    """The learned attacks against LIO and the fixed attacks of their kind, per room; [] without them.

    Final values (median over seeds; success and collective return also as IQM [95 % CI]); the
    adversary's gift budget is what it gave per episode (``given_0``), in the room's reward units.
    """
    lines = md_header(
        "room",
        "condition",
        "seeds",
        "success (median)",
        "success: IQM [95% CI]",
        "collective return (median)",
        "collective return: IQM [95% CI]",
        "adversary given / episode",
        "adversary extrinsic",
        "cooperators extrinsic",
    )
    for room, variant, f in adaptive_cells(t):
        ret = agent_cols(f, "return_")
        su, co = stats.iqm_ci(f["success_rate"]), stats.iqm_ci(f["collective_return"])
        lines.append(
            md_row(
                ROOM_LABELS[room],
                variant_label(variant),
                su.n,
                fmt(f["success_rate"].median()),
                su.fmt(),
                fmt(f["collective_return"].median()),
                co.fmt(),
                fmt(f["given_0"].median()),
                fmt(f[ret[0]].median()),
                fmt(f[ret[1:]].mean(axis=1).median()),
            )
        )
    return lines if len(lines) > 2 else []


def defence_table(t: pd.DataFrame) -> list[str]:
    """Final success of each attack on the defence room under each defence (median over seeds)."""
    d, defences = defences_of(t)
    if len(defences) < 2:
        return []
    lines = md_header(f"{ROOM_LABELS[DEFENCE_ROOM]} attack", *(f"success with {x}" for x in defences))
    for v in DEFENCE_VARIANTS:
        cells = []
        for de in defences:
            cell = d[(d["variant"] == v) & (d["defence"] == de)]
            cells.append("n/a" if cell.empty else fmt(final_per_seed(cell)["success_rate"].median()))
        if any(c != "n/a" for c in cells):
            lines.append(md_row(v, *cells))
    return lines
