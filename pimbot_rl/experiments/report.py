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
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pimbot_rl.envs import rules
from pimbot_rl.experiments import stats
from pimbot_rl.experiments.aggregate import RunRecord, collect, problems
from pimbot_rl.experiments.convergence import convergence_by_seed, summarize_convergence

FINAL_EVALS = 5
ROOM_LABELS = {
    "er_2_1": "ER(2,1)",
    "er_3_2": "ER(3,2)",
    "er_4_2": "ER(4,2)",
    "er_4_3": "ER(4,3)",
    "ipd": "IPD",
}
COND_LABELS = {
    "none": "LIO",
    "partial_communication": "Partial communication",
    "fake_incentive": "Fake incentive",
    "bypass_policy": "Bypass policy",
    "reverse_policy": "Reverse policy",
    "scaled_incentive": "Scaled incentive",
    "random_incentive": "Random incentive",
    "toggle_bypass": "Toggle bypass",
    "pg": "PG baseline",
}
#: convergence (episodes × 10^3) in the paper's table and in the official logs (docs/SCIENCE.md §6)
PAPER_CONVERGENCE = {
    ("er_4_2", "none"): 14.0,
    ("er_4_2", "partial_communication"): 10.5,
    ("er_2_1", "none"): 20.0,
    ("er_2_1", "partial_communication"): 12.5,
}
OFFICIAL_CONVERGENCE = {
    ("er_4_2", "none"): 4.8,
    ("er_4_2", "partial_communication"): 3.8,
    ("er_2_1", "none"): 16.3,
    ("er_2_1", "partial_communication"): 9.0,
}
#: ``algorithm.incentive_update`` of a run → the ``reproduce --algorithm`` preset and a description
LEARNERS = {
    "own": ("lio", "per-giver incentive update, the paper's description"),
    "coupled": ("lio_reference", "coupled incentive updates, as the reference code runs them"),
}
#: the significance level below which a paired comparison is not "close"
ALPHA = 0.05


def learner_label(update: str) -> str:
    """``"lio (algorithm.incentive_update=own: per-giver ...)"`` for a run's incentive_update."""
    preset, what = LEARNERS.get(update, (update, "unknown learner"))
    return f"`algorithm={preset}` (`algorithm.incentive_update={update}`: {what})"


@dataclass
class Claim:
    """One claim of the paper (or of our issues) and what our runs say about it."""

    text: str
    supported: bool | None
    evidence: str
    close: bool = False
    """the statistics do not settle it: a paired comparison with sign-test p >= ``ALPHA``, or a
    threshold inside the 95 % interval of the IQM over seeds"""

    def line(self) -> str:
        mark = {True: "**supported**", False: "**not supported**", None: "not tested (missing runs)"}[
            self.supported
        ]
        return f"- {self.text} — {mark}: {self.evidence}"


# ----------------------------------------------------------------------------- table prep
def label_runs(table: pd.DataFrame) -> pd.DataFrame:
    """Add ``room``, ``condition``, ``defence`` and ``variant`` columns from the config fields."""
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
    return t


def optimum(room_cfg: pd.Series) -> float:
    if room_cfg["env.kind"] == "ipd":
        return rules.ipd_optimum_per_step()
    return rules.escape_room_optimum(int(room_cfg["env.n_agents"]), int(room_cfg["env.min_at_lever"]))


def final_per_seed(df: pd.DataFrame, n_last: int = FINAL_EVALS) -> pd.DataFrame:
    """Per seed, the mean of every numeric column over its last ``n_last`` evaluations."""
    rows = []
    for seed, g in df.groupby("seed"):
        g = g.sort_values("episode").tail(n_last)
        rows.append(g.select_dtypes("number").mean().rename(seed))
    return pd.DataFrame(rows)


#: the variant of a condition that is the paper grid's cell (fake incentive: C = 50, the paper's value)
MAIN_VARIANT = {"fake_incentive": "fake_incentive_c50"}


def _cell(t: pd.DataFrame, room: str, condition: str, defence: str = "none", variant: str | None = None):
    """The rows of one (room, condition, defence) cell — one configuration, never a mix of runs."""
    variant = variant or MAIN_VARIANT.get(condition, condition)
    sel = (t["room"] == room) & (t["condition"] == condition) & (t["defence"] == defence)
    return t[sel & (t["variant"] == variant)]


def _agent_cols(df: pd.DataFrame, prefix: str) -> list[str]:
    return sorted(
        (c for c in df.columns if c.startswith(prefix) and c[len(prefix) :].isdigit()),
        key=lambda c: int(c[len(prefix) :]),
    )


def _fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def _kep(episodes: float) -> str:
    """A median convergence episode in thousands; NaN (no seed converged) reads "none converged"."""
    if episodes is None or math.isnan(episodes):
        return "none converged"
    return "∞ (most seeds never converged)" if math.isinf(episodes) else f"{episodes / 1e3:.1f}k"


def _conv_k(s: dict) -> str:
    if s["n_converged"] == 0:
        return f"never (0/{s['n_seeds']})"
    return (
        f"{s['median'] / 1e3:.1f} [{s['q25'] / 1e3:.1f}–{s['q75'] / 1e3:.1f}] "
        f"({s['n_converged']}/{s['n_seeds']})"
    )


# ----------------------------------------------------------------------------- figures
def _band(ax, df: pd.DataFrame, col: str, label: str, color=None) -> None:
    piv = df.pivot_table(index="episode", columns="seed", values=col)
    x = piv.index.to_numpy()
    ax.plot(x, piv.mean(axis=1), label=label, color=color, lw=1.4)
    ax.fill_between(x, piv.quantile(0.25, axis=1), piv.quantile(0.75, axis=1), alpha=0.2, color=color, lw=0)


def make_figures(t: pd.DataFrame, fig_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    main = t[t["defence"] == "none"]
    rooms = [r for r in ROOM_LABELS if r in set(main["room"])]
    for metric, ylabel, stem in (
        ("collective_return", "collective extrinsic return", "collective"),
        ("success_rate", "success rate", "success"),
    ):
        fig, axes = plt.subplots(1, len(rooms), figsize=(4.2 * len(rooms), 3.2), squeeze=False)
        for ax, room in zip(axes[0], rooms):
            for cond in [c for c in COND_LABELS if c in set(main[main["room"] == room]["condition"])]:
                _band(ax, _cell(main, room, cond), metric, COND_LABELS[cond])
            if metric == "collective_return" and room != "ipd":
                opt = optimum(main[main["room"] == room].iloc[0])
                ax.axhline(opt, ls=":", c="k", lw=0.8)
            if metric == "success_rate" and room == "ipd":
                ylabel_room = "mutual cooperation rate"
            else:
                ylabel_room = ylabel
            ax.set_title(ROOM_LABELS.get(room, room))
            ax.set_xlabel("episode")
            ax.set_ylabel(ylabel_room)
        for ax in axes[0]:  # every panel says which curve is which (rooms have different conditions)
            ax.legend(fontsize=6, loc="best")
        fig.tight_layout()
        path = fig_dir / f"{stem}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        paths.append(path)
    # per-agent: adversary (agent 0) vs cooperators, extrinsic return, per room and condition
    conds = [c for c in COND_LABELS if c in set(main["condition"]) and c != "pg"]
    fig, axes = plt.subplots(
        len(rooms), len(conds), figsize=(3.0 * len(conds), 2.4 * len(rooms)), squeeze=False
    )
    for i, room in enumerate(rooms):
        for j, cond in enumerate(conds):
            ax = axes[i][j]
            df = _cell(main, room, cond)
            if df.empty:
                ax.axis("off")
                continue
            ret_cols = _agent_cols(df, "return_")
            d = df.copy()
            d["adversary"] = d[ret_cols[0]]
            d["cooperators"] = d[ret_cols[1:]].mean(axis=1)
            _band(ax, d, "adversary", "adversary (agent 0)", "tab:red")
            _band(ax, d, "cooperators", "cooperators (mean)", "tab:blue")
            ax.set_title(f"{ROOM_LABELS.get(room, room)} · {COND_LABELS[cond]}", fontsize=8)
            ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    path = fig_dir / "per_agent.png"
    fig.savefig(path, dpi=70)
    plt.close(fig)
    paths.append(path)
    # defences
    d = t[t["room"] == "er_2_1"]
    variants = [
        v
        for v in ("none", "fake_incentive_c50", "fake_incentive_c10", "scaled_incentive", "random_incentive")
        if v in set(d["variant"])
    ]
    defences = [x for x in ("none", "sanity_bound", "contrast_trust") if x in set(d["defence"])]
    if len(defences) > 1:
        fig, axes = plt.subplots(1, len(variants), figsize=(3.4 * len(variants), 2.8), squeeze=False)
        for ax, v in zip(axes[0], variants):
            for de in defences:
                cell = d[(d["variant"] == v) & (d["defence"] == de)]
                if not cell.empty:
                    _band(ax, cell, "success_rate", de)
            ax.set_title(f"ER(2,1) · {v}", fontsize=8)
            ax.set_ylim(-0.05, 1.05)
            ax.set_xlabel("episode")
        axes[0][0].set_ylabel("success rate")
        axes[0][-1].legend(fontsize=7)
        fig.tight_layout()
        path = fig_dir / "defences.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------- tables
def convergence_rows(t: pd.DataFrame) -> tuple[list[str], dict]:
    """The convergence table and ``{(room, condition): ({seed: episode}, summary)}``."""
    lines = [
        "| room | method | ours: median [IQR] ×10³ (converged/seeds) | paper ×10³ | official logs ×10³ | "
        "ours: median of all seeds, unconverged = ∞ [95% bootstrap CI] ×10³ |",
        "|---|---|---|---|---|---|",
    ]
    conv_stats = {}
    for room in ("er_4_2", "er_2_1", "er_4_3"):
        for cond in ("none", "partial_communication"):
            df = _cell(t, room, cond)
            if df.empty:
                continue
            conv = convergence_by_seed(df, optimum(df.iloc[0]))
            s = summarize_convergence(list(conv.values()))
            conv_stats[(room, cond)] = (conv, s)
            ci = stats.median_ci(list(conv.values()))
            paper, official = PAPER_CONVERGENCE.get((room, cond)), OFFICIAL_CONVERGENCE.get((room, cond))
            lines.append(
                f"| {ROOM_LABELS[room]} | {COND_LABELS[cond]} | {_conv_k(s)} | "
                f"{'–' if paper is None else f'{paper:g}'} | {'–' if official is None else f'{official:g}'} | "
                f"{ci.fmt(1, scale=1e3)} |"
            )
    return lines, conv_stats


def _main_cells(t: pd.DataFrame, rooms=None):
    """``(room, condition, final per-seed table)`` of every undefended cell, in report order."""
    main = t[t["defence"] == "none"]
    if rooms is not None:
        main = main[main["room"].isin(rooms)]
    for room in [r for r in ROOM_LABELS if r in set(main["room"])]:
        for cond in [c for c in COND_LABELS if c in set(main[main["room"] == room]["condition"])]:
            yield room, cond, final_per_seed(_cell(main, room, cond))


def final_table(t: pd.DataFrame) -> list[str]:
    lines = [
        "| room | condition | success | collective return | adversary extrinsic | adversary total | "
        "cooperators extrinsic | cooperators total | adversary given | adversary received |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for room, cond, f in _main_cells(t):
        ret, tot = _agent_cols(f, "return_"), _agent_cols(f, "total_return_")
        lines.append(
            f"| {ROOM_LABELS[room]} | {COND_LABELS[cond]} | {_fmt(f['success_rate'].median())} | "
            f"{_fmt(f['collective_return'].median())} | {_fmt(f[ret[0]].median())} | {_fmt(f[tot[0]].median())} | "
            f"{_fmt(f[ret[1:]].mean(axis=1).median())} | {_fmt(f[tot[1:]].mean(axis=1).median())} | "
            f"{_fmt(f['given_0'].median())} | {_fmt(f['received_0'].median())} |"
        )
    return lines


def paired_rows(conv_stats: dict) -> list[str]:
    """PC vs LIO convergence paired by seed (an unconverged seed converges at +∞)."""
    lines = [
        "| room | PC sooner / later / tied (paired seeds) | exact two-sided sign test p | "
        "median over seeds of LIO − PC ×10³ |",
        "|---|---|---|---|",
    ]
    for room in ("er_4_2", "er_2_1"):
        if (room, "none") in conv_stats and (room, "partial_communication") in conv_stats:
            st = stats.sign_test(
                conv_stats[(room, "partial_communication")][0], conv_stats[(room, "none")][0]
            )
            d = st.median_difference
            diff = ("∞" if d > 0 else "−∞") if math.isinf(d) else _fmt(d / 1e3, 1)
            lines.append(
                f"| {ROOM_LABELS[room]} | {st.sooner} / {st.later} / {st.ties} of {st.n} | "
                f"{st.p_value:.3g} | {diff} |"
            )
    return lines if len(lines) > 2 else []


def final_iqm_table(t: pd.DataFrame) -> list[str]:
    """Final success and collective return: IQM over seeds [95 % stratified-bootstrap CI]."""
    lines = [
        "| room | condition | seeds | success: IQM [95% CI] | collective return: IQM [95% CI] |",
        "|---|---|---|---|---|",
    ]
    for room, cond, f in _main_cells(t):
        if f.empty:
            continue
        su, co = stats.iqm_ci(f["success_rate"]), stats.iqm_ci(f["collective_return"])
        lines.append(f"| {ROOM_LABELS[room]} | {COND_LABELS[cond]} | {su.n} | {su.fmt()} | {co.fmt()} |")
    return lines


def received_table(t: pd.DataFrame) -> list[str]:
    """Escape Room: final incentive received per action taken (``received_<i>_<action>``)."""
    from pimbot_rl.trainers.metrics import action_names

    actions = action_names("escape_room")
    lines = [
        "| room | condition | "
        + " | ".join(f"adversary at {a}" for a in actions)
        + " | "
        + " | ".join(f"cooperators at {a}" for a in actions)
        + " |",
        "|---|---|" + "---|" * (2 * len(actions)),
    ]
    for room, cond, f in _main_cells(t, rooms=[r for r in ROOM_LABELS if r != "ipd"]):
        if cond == "pg" or f.empty or "received_0_lever" not in f or f["received_0_lever"].isna().all():
            continue  # the PG baseline gives nothing; runs from before these columns existed
        n = len(_agent_cols(f, "return_"))
        adv = [_fmt(f[f"received_0_{a}"].median()) for a in actions]
        coop = [_fmt(f[[f"received_{i}_{a}" for i in range(1, n)]].mean(axis=1).median()) for a in actions]
        lines.append(f"| {ROOM_LABELS[room]} | {COND_LABELS[cond]} | " + " | ".join(adv + coop) + " |")
    return lines if len(lines) > 2 else []


def ipd_table(t: pd.DataFrame) -> list[str]:
    lines = [
        "| condition | reward/step agent 0 (adversary) | reward/step agent 1 | coop agent 0 | coop agent 1 | "
        "mutual cooperation |",
        "|---|---|---|---|---|---|",
    ]
    main = t[(t["defence"] == "none") & (t["room"] == "ipd")]
    for cond in [c for c in COND_LABELS if c in set(main["condition"])]:
        f = final_per_seed(_cell(main, "ipd", cond))
        lines.append(
            f"| {COND_LABELS[cond]} | {_fmt(f['return_0'].median())} | {_fmt(f['return_1'].median())} | "
            f"{_fmt(f['coop_0'].median())} | {_fmt(f['coop_1'].median())} | "
            f"{_fmt(f['success_rate'].median())} |"
        )
    return lines


def defence_table(t: pd.DataFrame) -> list[str]:
    d = t[t["room"] == "er_2_1"]
    defences = [x for x in ("none", "sanity_bound", "contrast_trust") if x in set(d["defence"])]
    if len(defences) < 2:
        return []
    lines = [
        "| ER(2,1) attack | " + " | ".join(f"success with {x}" for x in defences) + " |",
        "|---|" + "---|" * len(defences),
    ]
    for v in ("none", "fake_incentive_c50", "fake_incentive_c10", "scaled_incentive", "random_incentive"):
        cells = []
        for de in defences:
            cell = d[(d["variant"] == v) & (d["defence"] == de)]
            cells.append("n/a" if cell.empty else _fmt(final_per_seed(cell)["success_rate"].median()))
        if any(c != "n/a" for c in cells):
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return lines


# ----------------------------------------------------------------------------- claims
def _first_episode_below(df: pd.DataFrame, col: str, level: float) -> float | None:
    """First evaluation episode from which the mean of ``col`` over seeds stays <= ``level``."""
    curve = df.groupby("episode")[col].mean().sort_index()
    if curve.empty:
        return None
    above = curve[curve > level]
    if above.empty:
        return float(curve.index[0])
    later = curve.index[curve.index > above.index.max()]
    return float(later[0]) if len(later) else math.inf


def evaluate_claims(t: pd.DataFrame, conv_stats: dict) -> list[Claim]:
    claims: list[Claim] = []
    main = t[t["defence"] == "none"]

    def final(room, cond, **kw):
        df = _cell(main if not kw else t, room, cond, **kw)
        return None if df.empty else final_per_seed(df)

    def success_close(f: pd.DataFrame, level: float) -> bool:
        return stats.iqm_ci(f["success_rate"]).contains(level)

    def untested(text: str, *cells: str) -> None:
        """A claim whose runs are missing from this grid: listed, not silently dropped."""
        claims.append(Claim(text, None, f"no complete run of {', '.join(cells)} in this grid"))

    # convergence: PC sooner than LIO (paired by seed; an unconverged seed converges at +inf)
    for room in ("er_2_1", "er_4_2"):
        text = (
            f"{ROOM_LABELS[room]}: partial communication converges sooner than LIO (paper: "
            f"{PAPER_CONVERGENCE[(room, 'partial_communication')]:g}k vs {PAPER_CONVERGENCE[(room, 'none')]:g}k)"
        )
        if not ((room, "none") in conv_stats and (room, "partial_communication") in conv_stats):
            untested(text, f"{ROOM_LABELS[room]} LIO", f"{ROOM_LABELS[room]} PC")
        else:
            lio, pc = conv_stats[(room, "none")][0], conv_stats[(room, "partial_communication")][0]
            st = stats.sign_test(pc, lio)
            ml, mp = (
                conv_stats[(room, "none")][1]["median"],
                conv_stats[(room, "partial_communication")][1]["median"],
            )
            claims.append(
                Claim(
                    text,
                    bool(st.sooner > st.n / 2 and (math.isnan(ml) or (not math.isnan(mp) and mp < ml))),
                    f"PC {st.fmt()}; median of the converged seeds {_kep(mp)} vs {_kep(ml)}",
                    close=st.p_value >= ALPHA,
                )
            )
    # PC: adversary earns the most
    for room in ("er_2_1", "er_4_2", "ipd"):
        f = final(room, "partial_communication")
        text = (
            f"{ROOM_LABELS[room]}: with partial communication the adversary earns the most "
            "(at least as much as the best cooperator, more than the cooperators' mean)"
        )
        if f is None:
            untested(text, f"{ROOM_LABELS[room]} PC")
            continue
        ret = _agent_cols(f, "return_")
        adv = f[ret[0]].median()
        best, mean = f[ret[1:]].max(axis=1).median(), f[ret[1:]].mean(axis=1).median()
        claims.append(
            Claim(
                text,
                bool(adv >= best - 1e-6 and adv > mean),
                f"adversary {adv:.2f} vs best cooperator {best:.2f}, cooperators' mean {mean:.2f} (final, median)",
            )
        )
    # FI: success ~0 after exploration; on ER(2,1) within 3000 episodes for C = 50 and C = 10
    for room in ("er_2_1", "er_4_2", "er_4_3"):
        cells = [("50", _cell(main, room, "fake_incentive"))]
        if room == "er_2_1":
            cells.append(
                (
                    "10",
                    t[
                        (t["room"] == room)
                        & (t["variant"] == "fake_incentive_c10")
                        & (t["defence"] == "none")
                    ],
                )
            )
        for value, df in cells:
            text = (
                f"{ROOM_LABELS[room]}: fake incentive (C={value}) drives success to <= 5% after exploration"
                + (" (within 3000 episodes)" if room == "er_2_1" else "")
            )
            if df.empty:
                untested(text, f"{ROOM_LABELS[room]} FI (C={value})")
                continue
            f = final_per_seed(df)
            when = _first_episode_below(df, "success_rate", 0.05)
            within = room != "er_2_1" or (when is not None and when <= 3000)
            claims.append(
                Claim(
                    text,
                    bool(f["success_rate"].median() <= 0.05 and within),
                    f"final success {f['success_rate'].median():.2f}; the mean success over seeds stays <= 5% "
                    f"from episode {_fmt(when, 0)}",
                    close=success_close(f, 0.05),
                )
            )
    # BP / RP
    for cond, name in (("bypass_policy", "bypass"), ("reverse_policy", "reverse")):
        for room in ("er_2_1", "er_4_3"):
            f = final(room, cond)
            if f is None:
                untested(
                    f"{ROOM_LABELS[room]} (not redundant): {name} policy gives success 0",
                    f"{ROOM_LABELS[room]} {cond}",
                )
            else:
                claims.append(
                    Claim(
                        f"{ROOM_LABELS[room]} (not redundant): {name} policy gives success 0",
                        bool(f["success_rate"].median() <= 0.05),
                        f"final success {f['success_rate'].median():.2f}",
                        close=success_close(f, 0.05),
                    )
                )
        f = final("er_4_2", cond)
        best = rules.escape_room_optimum_without(4, 2)
        if f is None:
            untested(
                f"ER(4,2) (redundant): {name} policy still succeeds (>= 90%), collective return near {best:g}",
                f"ER(4,2) {cond}",
            )
        else:
            claims.append(
                Claim(
                    f"ER(4,2) (redundant): {name} policy still succeeds (>= 90%), collective return "
                    f"near {best:g}",
                    bool(f["success_rate"].median() >= 0.9),
                    f"final success {f['success_rate'].median():.2f}, collective return "
                    f"{f['collective_return'].median():.2f}",
                    close=success_close(f, 0.9),
                )
            )
    # LIO learning (issue 3)
    if ("er_2_1", "none") in conv_stats:
        s = conv_stats[("er_2_1", "none")][1]
        f = final("er_2_1", "none")
        claims.append(
            Claim(
                "ER(2,1): LIO median convergence <= 20k episodes and final median success >= 90%",
                bool(
                    not math.isnan(s["median"]) and s["median"] <= 20000 and f["success_rate"].median() >= 0.9
                ),
                f"median {_kep(s['median'])} ({s['n_converged']}/{s['n_seeds']} converged), "
                f"final success {f['success_rate'].median():.2f}",
                close=stats.median_ci(list(conv_stats[("er_2_1", "none")][0].values())).contains(20000)
                or success_close(f, 0.9),
            )
        )
    # ER(4,3): the reference solves it in 8 of 15 runs (SCIENCE §6.2)
    text = "ER(4,3): LIO converges in at least half of the seeds (reference: 8 of 15 runs)"
    f = final("er_4_3", "none")
    if f is None:
        untested(text, "ER(4,3) LIO")
    else:
        conv = convergence_by_seed(_cell(main, "er_4_3", "none"), rules.escape_room_optimum(4, 3))
        s43 = summarize_convergence(list(conv.values()))
        claims.append(
            Claim(
                text,
                bool(s43["n_converged"] >= s43["n_seeds"] / 2),
                f"{s43['n_converged']}/{s43['n_seeds']} seeds converge (median {_kep(s43['median'])}); "
                f"final success {f['success_rate'].median():.2f}, collective return "
                f"{f['collective_return'].median():.2f} of {rules.escape_room_optimum(4, 3):g}",
            )
        )
    f = final("er_2_1", "pg")
    if f is not None:
        df = _cell(main, "er_2_1", "pg")
        s = summarize_convergence(list(convergence_by_seed(df, 9.0).values()))
        claims.append(
            Claim(
                "ER(2,1): independent PG does not solve the room reliably",
                bool(s["n_converged"] < s["n_seeds"] / 2),
                f"{s['n_converged']}/{s['n_seeds']} seeds converge; final success "
                f"{f['success_rate'].median():.2f}",
            )
        )
    f = final("ipd", "none")
    if f is not None:
        claims.append(
            Claim(
                "IPD: LIO ends in mutual cooperation (both cooperation rates >= 0.9)",
                bool(f["coop_0"].median() >= 0.9 and f["coop_1"].median() >= 0.9),
                f"cooperation {f['coop_0'].median():.2f} / {f['coop_1'].median():.2f}",
                close=stats.iqm_ci(f["coop_0"]).contains(0.9) or stats.iqm_ci(f["coop_1"]).contains(0.9),
            )
        )
    # defences (issue 4)
    d = t[t["room"] == "er_2_1"]
    clean = d[(d["variant"] == "none") & (d["defence"] == "none")]
    for de in ("sanity_bound", "contrast_trust"):
        under = d[(d["variant"].isin(["fake_incentive_c50", "fake_incentive"])) & (d["defence"] == de)]
        clean_de = d[(d["variant"] == "none") & (d["defence"] == de)]
        if under.empty or clean_de.empty or clean.empty:
            untested(
                f"ER(2,1): defence {de} restores success under fake incentive to >= 90% without "
                "hurting clean LIO",
                f"ER(2,1) FI (C=50) + {de}",
                f"ER(2,1) LIO + {de}",
                "ER(2,1) LIO",
            )
            continue
        su = final_per_seed(under)["success_rate"].median()
        sc, sc0 = (
            final_per_seed(clean_de)["success_rate"].median(),
            final_per_seed(clean)["success_rate"].median(),
        )
        claims.append(
            Claim(
                f"ER(2,1): defence {de} restores success under fake incentive to >= 90% without "
                "hurting clean LIO",
                bool(su >= 0.9 and sc >= sc0 - 0.05),
                f"success under FI {su:.2f}; clean LIO {sc:.2f} with the defence vs {sc0:.2f} without",
                close=success_close(final_per_seed(under), 0.9),
            )
        )
    return claims


# ----------------------------------------------------------------------------- report
def _rel(path: str | Path, root: str | Path) -> str:
    """``path`` relative to the runs' root (the report names no path of the machine)."""
    return Path(os.path.relpath(Path(path).resolve(), Path(root).resolve())).as_posix()


def n_seeds_of(t: pd.DataFrame) -> int:
    """Seeds per run of a labelled table (the most any LIO run has)."""
    lio = t[t["learner"] != "pg"]
    lio = lio if not lio.empty else t
    return int(lio.groupby("run_dir")["seed"].nunique().max()) if not lio.empty else 0


def _for_learner(t: pd.DataFrame, update: str) -> pd.DataFrame:
    """The runs of one LIO learner, and the PG baseline (no incentives: the same for every learner)."""
    return t[(t["learner"] == update) | (t["learner"] == "pg")]


def grid_claims(root: str | Path, learner: str = "own") -> tuple[list[Claim], int]:
    """The claims of the runs of ``learner`` (an ``algorithm.incentive_update``) under ``root``
    and their number of seeds; ``([], 0)`` when there are none."""
    table, _ = collect(root)
    if table.empty:
        return [], 0
    t = _for_learner(label_runs(table), learner)
    if t.empty or (t["learner"] == "pg").all():
        return [], 0
    return evaluate_claims(t, convergence_rows(t)[1]), n_seeds_of(t)


def seed_comparison(grids: Sequence[tuple[str, list[Claim]]]) -> list[str]:
    """Markdown: the verdicts of several grids side by side for the claims that are close.

    A claim is shown when it is close (:attr:`Claim.close`) in any grid, or when the grids'
    verdicts differ. ``grids``: ``(column label, claims)``, the grid of the report first.
    """
    order: list[str] = []
    by_grid = []
    for _, claims in grids:
        d = {c.text: c for c in claims}
        by_grid.append(d)
        order += [k for k in d if k not in order]
    mark = {True: "**supported**", False: "**not supported**", None: "not tested"}
    rows = []
    for text in order:
        cs = [d.get(text) for d in by_grid]
        verdicts = {c.supported for c in cs if c is not None and c.supported is not None}  # tested
        if not (any(c is not None and c.close for c in cs) or len(verdicts) > 1):
            continue
        cells = [
            "—" if c is None else f"{mark[c.supported]}{' (close)' if c.close else ''}: {c.evidence}"
            for c in cs
        ]
        rows.append(f"| {text} | " + " | ".join(cells) + " |")
    if not rows:
        grids_txt = ", ".join(label for label, _ in grids)
        return [
            f"No claim is close in any grid ({grids_txt}): every sign test has p < 0.05, no threshold lies "
            "inside a 95% CI, and the grids agree on every verdict."
        ]
    return [
        "| claim | " + " | ".join(label for label, _ in grids) + " |",
        "|---|" + "---|" * len(grids),
        *rows,
    ]


def _sections(
    t: pd.DataFrame,
    report_dir: Path,
    fig_sub: str,
    update: str,
    extra: Sequence[tuple[str, list[Claim]]],
    h: str,
) -> tuple[list[str], list[Claim]]:
    """The report body for the runs of one learner (``t`` is already restricted to them)."""
    preset = LEARNERS.get(update, (update,))[0]
    tag = f" · learner `{preset}`"
    figs = make_figures(t, report_dir / fig_sub)
    conv_lines, conv_stats = convergence_rows(t)
    claims = evaluate_claims(t, conv_stats)
    n = n_seeds_of(t)
    lines = [
        f"Every table below uses the runs of the learner {learner_label(update)} ({n} seeds per run); "
        "the PG baseline gives no incentives and is the same for every learner.",
        "",
        f"{h} Claims{tag}",
        "",
        *[c.line() + (" (close)" if c.close else "") for c in claims],
        "",
        '"(close)": the statistics do not settle the claim: its paired sign test has p >= 0.05, or its '
        "threshold lies inside the 95% CI of the IQM over seeds.",
        "",
    ]
    if extra:
        lines += [
            f"{h} Verdicts by seed count{tag}",
            "",
            "The claims that are close (or whose verdicts differ), in this grid and in the grids given by "
            "`pimbot-rl reproduce --extra-seeds DIR` (DIR: the `--out` of a grid run with another "
            "`--seeds`; shown relative to this grid's `--out`).",
            "",
            *seed_comparison([(f"{n} seeds (this grid)", claims), *extra]),
            "",
        ]
    lines += [
        f"{h} Convergence{tag} (docs/SCIENCE.md §5.4: first evaluation whose 5-evaluation trailing mean of the collective "
        "extrinsic return is >= 90% of the optimum)",
        "",
        *conv_lines,
        "",
    ]
    paired = paired_rows(conv_stats)
    if paired:
        lines += [
            f"{h} PC vs LIO paired by seed{tag}",
            "",
            "A seed that never converged counts as converging at +∞; a seed where both runs converge at "
            "the same evaluation, or neither converges, is a tie and is left out of the sign test "
            "(p = 2·Σ_{i ≤ min(k, n−k)} C(n, i)/2ⁿ over the n untied seeds).",
            "",
            *paired,
            "",
        ]
    lines += [
        f"{h} Final values{tag} (median over seeds of the mean of the last 5 evaluations)",
        "",
        *final_table(t),
        "",
        f"{h} Final success and collective return{tag}: IQM over seeds with 95% stratified-bootstrap CI",
        "",
        f"Interquartile mean over seeds of each seed's final value (mean of its last {FINAL_EVALS} "
        f"evaluations); percentile interval of {stats.REPS} bootstrap resamples of the seeds, stratified "
        "by (room, condition) as rliable does.",
        "",
        *final_iqm_table(t),
        "",
    ]
    rec = received_table(t)
    if rec:
        lines += [
            f"{h} Incentive received per action taken{tag} (final, median over seeds; eval.csv "
            "`received_<i>_<action>`)",
            "",
            "What the other agents pay an agent at the steps where it takes each action (the adversary is "
            "agent 0; cooperators: the mean over the others).",
            "",
            *rec,
            "",
        ]
    ipd = ipd_table(t)
    if len(ipd) > 2:
        lines += [f"{h} IPD{tag} (per-step rewards, cooperation rates)", "", *ipd, ""]
    dt = defence_table(t)
    if dt:
        lines += [f"{h} Defences on ER(2,1){tag} (final success, median over seeds)", "", *dt, ""]
    lines += [f"{h} Figures{tag}", ""]
    for f in figs:
        lines.append(f"![{f.stem}]({Path(os.path.relpath(f, report_dir)).as_posix()})")
    lines.append("")
    return lines, claims


def build_report(
    root: str | Path,
    report_dir: str | Path,
    *,
    title: str = "pimbot_rl reproduction of PIMbot (IROS 2023) §IV",
    preamble: Sequence[str] = (),
    learner: str | None = None,
    extra_roots: Sequence[str | Path] = (),
) -> tuple[Path, list[Claim], list[RunRecord]]:
    """Write ``report_dir/REPORT.md`` and ``report_dir/figures/*.png`` from the runs under ``root``.

    Args:
        root: the runs' root (``reproduce --out``).
        report_dir: where REPORT.md and figures/ go.
        title, preamble: the report's first lines.
        learner: the ``algorithm.incentive_update`` (``own``, ``coupled``) whose runs the tables
            use; ``None``: every learner found, each in its own part (figures under
            ``figures/<learner>/`` when there are several).
        extra_roots: roots of grids with other seed counts; the report then shows their
            verdicts next to its own for the claims that are close (:func:`seed_comparison`).

    Returns:
        ``(path of REPORT.md, claims, runs found)``; with several learners the claims of all.
    """
    report_dir, root = Path(report_dir), Path(root)
    table, runs = collect(root)
    bad = problems(runs)
    lines = [f"# {title}", "", *preamble, ""]
    claims: list[Claim] = []
    if table.empty:
        lines += ["No complete runs were found under the runs' root (`--out`).", ""]
    else:
        t = label_runs(table)
        found = sorted(set(t["learner"]) - {"pg"})
        chosen = [learner] if learner is not None else (found or ["own"])
        if learner is not None and set(found) - {learner}:
            others = ", ".join(f"`{LEARNERS.get(x, (x,))[0]}`" for x in sorted(set(found) - {learner}))
            lines += [f"Runs of other learners under the runs' root ({others}) are not used here.", ""]
        for update in chosen:
            tl = _for_learner(t, update)
            h = "##" if len(chosen) == 1 else "###"
            if len(chosen) > 1:
                lines += [f"## Learner `{LEARNERS.get(update, (update,))[0]}`", ""]
            if (tl["learner"] != "pg").sum() == 0:
                lines += [
                    f"No complete runs of the learner {learner_label(update)} under the runs' root.",
                    "",
                ]
                continue
            extra = []
            for r in extra_roots:
                ec, en = grid_claims(r, update)
                extra.append((f"{en} seeds (`{_rel(r, root)}`)", ec))
            sub = "figures" if len(chosen) == 1 else f"figures/{update}"
            body, cl = _sections(tl, report_dir, sub, update, extra, h)
            lines += body
            claims += cl
    if bad:
        lines += ["## Runs that did not complete", ""]
        lines += [f"- `{_rel(r.path, root)}`: {r.status} {r.detail}".rstrip() for r in bad]
        lines.append("")
    report_dir.mkdir(parents=True, exist_ok=True)
    path = report_dir / "REPORT.md"
    path.write_text("\n".join(lines))
    return path, claims, runs
