"""One verdict per claim of the PIMbot paper (and of our issues), from the labelled table of one learner."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd

from pimbot_rl.envs import rules
from pimbot_rl.experiments import stats
from pimbot_rl.experiments.convergence import convergence_by_seed, summarize_convergence
from pimbot_rl.experiments.report.cells import agent_cols, final_per_seed, fmt, kep, select_cell
from pimbot_rl.experiments.report.paper import PAPER_CONVERGENCE, ROOM_LABELS

#: the significance level below which a paired comparison is not "close"
ALPHA = 0.05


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
        df = select_cell(main if not kw else t, room, cond, **kw)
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
                    f"PC {st.fmt()}; median of the converged seeds {kep(mp)} vs {kep(ml)}",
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
        ret = agent_cols(f, "return_")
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
        cells = [("50", select_cell(main, room, "fake_incentive"))]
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
                    f"from episode {fmt(when, 0)}",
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
                f"median {kep(s['median'])} ({s['n_converged']}/{s['n_seeds']} converged), "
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
        conv = convergence_by_seed(select_cell(main, "er_4_3", "none"), rules.escape_room_optimum(4, 3))
        s43 = summarize_convergence(list(conv.values()))
        claims.append(
            Claim(
                text,
                bool(s43["n_converged"] >= s43["n_seeds"] / 2),
                f"{s43['n_converged']}/{s43['n_seeds']} seeds converge (median {kep(s43['median'])}); "
                f"final success {f['success_rate'].median():.2f}, collective return "
                f"{f['collective_return'].median():.2f} of {rules.escape_room_optimum(4, 3):g}",
            )
        )
    f = final("er_2_1", "pg")
    if f is not None:
        df = select_cell(main, "er_2_1", "pg")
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
