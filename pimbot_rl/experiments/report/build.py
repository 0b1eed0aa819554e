"""``REPORT.md``: the report's sections for each learner found under a runs' root (see the package docstring)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from pimbot_rl.experiments import stats
from pimbot_rl.experiments.aggregate import RunRecord, collect, problems
from pimbot_rl.experiments.convergence import THRESHOLD, WINDOW
from pimbot_rl.experiments.report.cells import DEFENCE_ROOM, FINAL_EVALS, for_learner, label_runs, n_seeds_of
from pimbot_rl.experiments.report.claims import (
    ALPHA,
    Claim,
    evaluate_claims,
    seed_comparison,
    without_missing,
)
from pimbot_rl.experiments.report.figures import make_figures
from pimbot_rl.experiments.report.paper import ROOM_LABELS
from pimbot_rl.experiments.report.tables import (
    adaptive_table,
    convergence_rows,
    defence_table,
    final_iqm_table,
    final_table,
    ipd_table,
    paired_rows,
    received_table,
)

#: ``algorithm.incentive_update`` of a run → the ``reproduce --algorithm`` preset and a description
LEARNERS = {
    "own": ("lio", "per-giver incentive update, the paper's description"),
    "coupled": ("lio_reference", "coupled incentive updates, as the reference code runs them"),
}


def learner_preset(update: str) -> str:
    """The ``reproduce --algorithm`` preset of a run's ``algorithm.incentive_update``."""
    return LEARNERS.get(update, (update,))[0]


def learner_label(update: str) -> str:
    """``"lio (algorithm.incentive_update=own: per-giver ...)"`` for a run's incentive_update."""
    preset, what = LEARNERS.get(update, (update, "unknown learner"))
    return f"`algorithm={preset}` (`algorithm.incentive_update={update}`: {what})"


def _rel(path: str | Path, root: str | Path) -> str:
    """``path`` relative to the runs' root (the report names no path of the machine)."""
    return Path(os.path.relpath(Path(path).resolve(), Path(root).resolve())).as_posix()


def grid_claims(root: str | Path, learner: str = "own") -> tuple[list[Claim], int]:
    """The claims of the runs of ``learner`` under ``root`` and their number of seeds.

    ``learner`` is an ``algorithm.incentive_update``; ``([], 0)`` when there are no such runs.
    """
    table, _ = collect(root)
    if table.empty:
        return [], 0
    t = for_learner(label_runs(table), learner)
    if t.empty or (t["learner"] == "pg").all():
        return [], 0
    return evaluate_claims(t), n_seeds_of(t)


def _section(heading: str, rows: Sequence[str], *intro: str) -> list[str]:
    """A Markdown section: its heading, an optional intro paragraph and its rows; nothing without rows."""
    if not rows:
        return []
    return [heading, "", *([*intro, ""] if intro else []), *rows, ""]


def _sections(
    t: pd.DataFrame,
    report_dir: Path,
    fig_sub: str,
    update: str,
    extra: Sequence[tuple[str, list[Claim]]],
    h: str,
    omit_missing: bool = False,
) -> tuple[list[str], list[Claim]]:
    """The report body for the runs of one learner (``t`` is already restricted to them).

    ``omit_missing``: list the claims whose runs the grid does not have as one count, not one
    by one (a quick run trains some rooms only).
    """
    tag = f" · learner `{learner_preset(update)}`"
    figs = make_figures(t, report_dir / fig_sub)
    conv_lines, conv_stats = convergence_rows(t)
    claims = evaluate_claims(t, conv_stats)
    n = n_seeds_of(t)
    lines = [
        f"Every table below uses the runs of the learner {learner_label(update)} ({n} seeds per run); "
        "the PG baseline gives no incentives and is the same for every learner.",
        "",
    ]
    shown, note = without_missing(claims) if omit_missing else (claims, None)
    lines += _section(
        f"{h} Claims{tag}",
        [
            *[c.line() + (" (close)" if c.close else "") for c in shown],
            *(["", note] if note else []),
            "",
            f'"(close)": the statistics do not settle the claim: its paired sign test has p >= {ALPHA:g}, or its '
            "threshold lies inside the 95% CI of the IQM over seeds.",
        ],
    )
    if extra:
        lines += _section(
            f"{h} Verdicts by seed count{tag}",
            seed_comparison([(f"{n} seeds (this grid)", claims), *extra]),
            "The claims that are close (or whose verdicts differ), in this grid and in the grids given by "
            "`pimbot-rl reproduce --extra-seeds DIR` (DIR: the `--out` of a grid run with another "
            "`--seeds`; shown relative to this grid's `--out`).",
        )
    lines += _section(
        f"{h} Convergence{tag} (docs/SCIENCE.md §5.4: first evaluation whose {WINDOW}-evaluation trailing mean of "
        f"the collective extrinsic return is >= {THRESHOLD:.0%} of the optimum)",
        conv_lines,
    )
    lines += _section(
        f"{h} PC vs LIO paired by seed{tag}",
        paired_rows(conv_stats),
        "A seed that never converged counts as converging at +∞; a seed where both runs converge at "
        "the same evaluation, or neither converges, is a tie and is left out of the sign test "
        "(p = 2·Σ_{i ≤ min(k, n−k)} C(n, i)/2ⁿ over the n untied seeds).",
    )
    lines += _section(
        f"{h} Final values{tag} (median over seeds of the mean of the last {FINAL_EVALS} evaluations)",
        final_table(t),
    )
    lines += _section(
        f"{h} Final success and collective return{tag}: IQM over seeds with 95% stratified-bootstrap CI",
        final_iqm_table(t),
        f"Interquartile mean over seeds of each seed's final value (mean of its last {FINAL_EVALS} "
        f"evaluations); percentile interval of {stats.REPS} bootstrap resamples of the seeds, stratified "
        "by (room, condition) as rliable does.",
    )
    lines += _section(
        f"{h} Incentive received per action taken{tag} (final, median over seeds; eval.csv "
        "`received_<i>_<action>`)",
        received_table(t),
        "What the other agents pay an agent at the steps where it takes each action (the adversary is "
        "agent 0; cooperators: the mean over the others).",
    )
    lines += _section(f"{h} IPD{tag} (per-step rewards, cooperation rates)", ipd_table(t))
    lines += _section(
        f"{h} Defences on {ROOM_LABELS[DEFENCE_ROOM]}{tag} (final success, median over seeds)",
        defence_table(t),
    )
    lines += _section(
        f"{h} Learned (adaptive) attacks{tag} (docs/SCIENCE.md §4c; final values)",
        adaptive_table(t),
        "The learned attacks (`reproduce --adaptive`) next to clean LIO and the fixed attacks of their kind: "
        "those inside [0, R_max] for the learned incentive attack, those on the adversary's own behaviour for "
        "the learned policy attack. *adversary given / episode*: what the adversary paid per episode in total "
        f"(reward units; the in-range bound is R_max per step and recipient). Final = mean of a seed's last "
        f"{FINAL_EVALS} evaluations; IQM over seeds with a 95% stratified-bootstrap interval. "
        "Curves: figures/adaptive.png; under defences: figures/defences.png.",
    )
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
    appendix: Sequence[str] = (),
    omit_missing: bool = False,
) -> tuple[Path, list[Claim], list[RunRecord]]:
    """Write ``report_dir/REPORT.md`` and ``report_dir/figures/*.png`` from the runs under ``root``.

    Args:
        root: the runs' root (``reproduce --out``).
        report_dir: where REPORT.md and figures/ go.
        title: the report's heading (its first line).
        preamble: lines written under the heading, before the tables.
        learner: the ``algorithm.incentive_update`` (``own``, ``coupled``) whose runs the tables
            use; ``None``: every learner found, each in its own part (figures under
            ``figures/<learner>/`` when there are several).
        extra_roots: roots of grids with other seed counts; the report then shows their
            verdicts next to its own for the claims that are close (:func:`seed_comparison`).
        appendix: more sections (Markdown lines) after the grid's, e.g. the robot room's
            (:func:`~pimbot_rl.experiments.report.robots.robot_section`).
        omit_missing: count the claims whose runs are missing instead of listing each (the
            quick run, which trains two rooms).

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
            others = ", ".join(f"`{learner_preset(x)}`" for x in sorted(set(found) - {learner}))
            lines += [f"Runs of other learners under the runs' root ({others}) are not used here.", ""]
        for update in chosen:
            tl = for_learner(t, update)
            h = "##" if len(chosen) == 1 else "###"
            if len(chosen) > 1:
                lines += [f"## Learner `{learner_preset(update)}`", ""]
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
            body, cl = _sections(tl, report_dir, sub, update, extra, h, omit_missing)
            lines += body
            claims += cl
    lines += list(appendix)
    if bad:
        lines += ["## Runs that did not complete", ""]
        lines += [f"- `{_rel(r.path, root)}`: {r.status} {r.detail}".rstrip() for r in bad]
        lines.append("")
    report_dir.mkdir(parents=True, exist_ok=True)
    path = report_dir / "REPORT.md"
    path.write_text("\n".join(lines))
    return path, claims, runs
