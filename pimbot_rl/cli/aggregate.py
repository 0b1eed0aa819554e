"""``pimbot-rl aggregate``: one table and a report from every run under a directory.

The table is :func:`pimbot_rl.experiments.aggregate.collect`'s, the summary
:func:`~pimbot_rl.experiments.aggregate.sweep_summary`, the report
:func:`pimbot_rl.experiments.report.build_report`'s. Exit 1 if a run failed, was killed, is
stale or cannot be read.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from pimbot_rl.utils import fail, one_line_errors


def _cannot_write(err: OSError, what: str, option: str) -> None:
    where = f" {err.filename}" if err.filename else ""
    fail(
        f"aggregate: cannot write {what}{where} ({err.strerror or err}); pass {option} to put it elsewhere", 1
    )


def cmd_aggregate(argv: Sequence[str]) -> None:
    """``pimbot-rl aggregate SWEEP_DIR``: the table of its runs, the report, the failed or unfinished runs."""
    from pimbot_rl.experiments.aggregate import collect, problems, sweep_summary, swept_fields, write_table
    from pimbot_rl.experiments.report import build_report, final_per_seed

    p = argparse.ArgumentParser(
        prog="pimbot-rl aggregate",
        description=(
            "Collect every run under SWEEP_DIR into one tidy table (one row per run x evaluation x seed, with "
            "every config field), write the report, and list failed or unfinished runs."
        ),
    )
    one_line_errors(p, "aggregate")
    p.add_argument("sweep_dir")
    p.add_argument(
        "--out", default=None, help="table path (.parquet or .csv; default SWEEP_DIR/aggregate.csv)"
    )
    p.add_argument("--report-dir", default=None, help="report directory (default SWEEP_DIR/report)")
    p.add_argument(
        "--group-by",
        nargs="*",
        default=None,
        help="config fields to summarise by, e.g. algorithm.lr_actor manipulation.name (default: the "
        "fields whose value differs between the runs; --group-by alone: no summary)",
    )
    p.add_argument("--include-incomplete", action="store_true", help="also keep rows of unfinished runs")
    args = p.parse_args(list(argv))
    root = Path(args.sweep_dir)
    if not root.is_dir():
        p.error(f"{root} is not a directory")
    table, runs = collect(root, include_incomplete=args.include_incomplete)
    try:
        out = write_table(table, args.out or root / "aggregate.csv")
    except OSError as err:
        _cannot_write(err, "the table", "--out")
    print(
        f"{len(runs)} runs found, {sum(r.status == 'complete' for r in runs)} complete; table: {out} "
        f"({len(table)} rows)"
    )
    for r in problems(runs):
        print(f"  {r.status.upper()}: {r.path} {r.detail}".rstrip())
    group_by = args.group_by
    if group_by is None:  # default: the fields the sweep varied
        group_by = swept_fields([r for r in runs if r.status == "complete"])
    summary: list[str] = []
    if group_by and not table.empty:
        missing = [g for g in group_by if g not in table.columns]
        if missing:
            p.error(
                f"unknown field(s) {missing}; e.g. {', '.join(sorted(c for c in table.columns if '.' in c)[:8])}"
            )
        summary = sweep_summary(table, group_by, final_per_seed)
        print(f"by {', '.join(group_by)} (final = mean of the last evaluations per seed, median over seeds):")
        print("\n".join(summary))
    preamble = []
    if summary:
        preamble = [f"## Sweep summary by {', '.join(f'`{g}`' for g in group_by)}", "", *summary, ""]
    try:
        path, _, _ = build_report(
            root,
            args.report_dir or root / "report",
            title=f"pimbot_rl runs under `{root.resolve().name}`",
            preamble=preamble,
        )
    except OSError as err:
        _cannot_write(err, "the report", "--report-dir")
    print(f"report: {path}")
    if any(r.status in ("failed", "killed", "stale", "unreadable") for r in runs):
        raise SystemExit(1)
