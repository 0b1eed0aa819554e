"""How long a run each claim needs: its verdict on disjoint 10-seed sets, run by run length.

A quick run (``reproduce --quick``) trains fewer episodes than the paper, so some claims cannot
be checked on it. Which ones is measured, not guessed: train the quick grid once with many
seeds (``reproduce --quick --seeds 100 --episodes E``), cut it into disjoint sets of
``set_size`` seeds (each a sample of what a quick run gives: a seed's run depends on the other
seeds of its batch only through float rounding, which LIO amplifies after thousands of
episodes) and truncate every run at shorter lengths (a run of ``L`` episodes is the
first ``L`` episodes of a longer one: nothing in training depends on the episode budget, and
every evaluation in the first ``L`` is the same). :func:`horizon_table` gives, for each claim
and length, in how many sets the claim is supported; the *horizon* of a claim is the shortest
length from which, at every longer length measured, at least ``agree`` of the sets give the
verdict of the longest length.

``python -m pimbot_rl.experiments.report.horizons --out ROOT --write docs/results/HORIZONS.md``
writes the table; :data:`~pimbot_rl.experiments.report.claims.NEEDS` holds the horizons the
report applies.

Examples:
    >>> import pandas as pd
    >>> t = pd.DataFrame({"seed": [0, 1, 2, 3], "episode": [10, 10, 20, 20]})
    >>> [sorted(s["seed"]) for s in seed_sets(t, 2)]
    [[0, 1], [2, 3]]
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from pimbot_rl.experiments.report.cells import for_learner, label_runs, md_header, md_row
from pimbot_rl.experiments.report.claims import NEEDS, evaluate_claims

#: the lengths (episodes) at which the claims are read by default
LENGTHS = (1000, 2000, 3000, 4000, 5000, 6000, 8000, 10000, 12000, 15000, 20000, 25000)


def seed_sets(t: pd.DataFrame, set_size: int = 10) -> list[pd.DataFrame]:
    """``t`` cut into disjoint sets of ``set_size`` consecutive seeds (a last, smaller set is dropped)."""
    seeds = sorted(t["seed"].unique())
    n = len(seeds) // set_size
    return [t[t["seed"].isin(seeds[k * set_size : (k + 1) * set_size])] for k in range(n)]


def verdicts(
    t: pd.DataFrame, lengths: Sequence[int], set_size: int = 10
) -> dict[str, dict[int, list[bool | None]]]:
    """``{claim text: {length: [verdict of each seed set]}}`` for the labelled table ``t`` of one learner."""
    out: dict[str, dict[int, list[bool | None]]] = {}
    for part in seed_sets(t, set_size):
        for length in lengths:
            cut = part[part["episode"] <= length]
            for c in evaluate_claims(cut, check_length=False):
                out.setdefault(c.text, {}).setdefault(length, []).append(c.supported)
    return out


def horizon(by_length: dict[int, list[bool | None]], agree: float = 0.9) -> tuple[int | None, bool | None]:
    """``(horizon, verdict)`` of one claim, from its seed sets' verdicts by run length.

    ``verdict`` is the majority verdict at the longest length; ``horizon`` the shortest length
    from which every longer one gives it in at least ``agree`` of the seed sets (None: never).

    Examples:
        >>> horizon({1000: [False, True], 2000: [True, True], 3000: [True, True]})
        (2000, True)
    """
    lengths = sorted(by_length)
    last = by_length[lengths[-1]]
    tested = [v for v in last if v is not None]
    if not tested:
        return None, None
    verdict = sum(tested) >= len(tested) / 2
    h = None
    for length in reversed(lengths):
        vals = by_length[length]
        if sum(v is verdict for v in vals) >= math.ceil(agree * len(vals)):
            h = length
        else:
            break
    return h, verdict


def horizon_table(
    root: str | Path,
    learner: str = "coupled",
    lengths: Sequence[int] = LENGTHS,
    set_size: int = 10,
    full: str | Path | None = None,
) -> list[str]:
    """Markdown: per claim, the seed sets that support it at each length, its horizon and the one the report uses.

    ``full``: the runs' root of a full-protocol grid of the same learner; its verdicts get a
    column (a horizon is only worth using where the verdict it settles on is the full one).
    """
    from pimbot_rl.experiments.aggregate import collect

    table, _ = collect(root)
    if table.empty:
        raise ValueError(f"no complete runs under {root}")
    t = for_learner(label_runs(table), learner)
    longest = int(t.groupby("run_dir")["episode"].max().min())
    lengths = [x for x in lengths if x <= longest] or [longest]
    if lengths[-1] != longest:
        lengths.append(longest)
    sets = len(seed_sets(t, set_size))
    if sets == 0:
        raise ValueError(f"the runs under {root} have fewer than {set_size} seeds")
    found = verdicts(t, lengths, set_size)
    used = {c.text: NEEDS.get(c.key) for c in evaluate_claims(t, check_length=False)}
    full_verdicts: dict[str, bool | None] = {}
    if full is not None:
        ft, _ = collect(full)
        if not ft.empty:
            full_verdicts = {
                c.text: c.supported
                for c in evaluate_claims(for_learner(label_runs(ft), learner), check_length=False)
            }
    lines = [
        f"Seed sets: {sets} disjoint sets of {set_size} seeds; cell: in how many sets the claim is supported "
        f"at that run length (`?`: its runs are missing).",
        "",
        *md_header(
            "claim",
            *(f"{x / 1e3:g}k" for x in lengths),
            f"verdict at {lengths[-1] / 1e3:g}k",
            "horizon",
            *(["full protocol (its grid)"] if full is not None else []),
            "report needs",
        ),
    ]
    for text, by_length in found.items():
        h, verdict = horizon(by_length)
        cells = []
        for x in lengths:
            vals = by_length.get(x, [])
            tested = [v for v in vals if v is not None]
            cells.append(f"{sum(tested)}/{len(tested)}" if tested else "?")
        need = used.get(text)
        lines.append(
            md_row(
                text,
                *cells,
                {True: "supported", False: "not supported", None: "?"}[verdict],
                "—" if h is None else f"{h / 1e3:g}k",
                *(
                    [{True: "supported", False: "not supported", None: "?"}[full_verdicts.get(text)]]
                    if full
                    else []
                ),
                "any" if need is None else f"{need / 1e3:g}k",
            )
        )
    return lines


#: the heading and method of docs/results/HORIZONS.md
HEADER = [
    "# How long a run each claim needs",
    "",
    "`pimbot-rl reproduce --quick` (`make run`) trains the paper's ER(2,1) and IPD cells at 10 seeds but "
    "fewer episodes than the paper's 25 000, to fit about 5 minutes on 2 cores. A claim is checked there only "
    "if its verdict is already the long-run one at that length in at least 9 of 10 repeated runs; the others "
    "read *not checked here*. This table is that measurement: the quick grid trained once at 100 seeds, cut "
    "into 10 disjoint sets of 10 seeds and read at shorter lengths. Each set is a sample of what a quick run "
    "gives: a seed's run does not depend on the other seeds of its batch beyond float rounding, which LIO's "
    "learning amplifies only after thousands of episodes (docs/SWEEPS.md, Packed). A run of L episodes is the "
    "first L episodes of a longer one. "
    "*horizon*: the shortest length from which every longer one measured gives the verdict of the longest in "
    ">= 9/10 sets; *full protocol*: the verdict of the 10-seed × 25 000-episode grid of docs/results/REPORT.md; "
    "*report needs*: the length the report requires (`pimbot_rl/experiments/report/claims.py::MEASURED`). A "
    "measured horizon is used only where the verdict it settles on is the full protocol's. Every other claim "
    "needs the paper's 25 000: censored convergence comparisons, claims that need LIO to have converged, and "
    "PG, which fails at any length but means something only where LIO succeeds and so needs LIO's horizon.",
    "",
    "Regenerate: `pimbot-rl reproduce --quick --seeds 100 --episodes 15000 --out OUT` (its report is not needed), "
    "then `python -m pimbot_rl.experiments.report.horizons --out OUT --full FULL --write docs/results/HORIZONS.md`, "
    "FULL being the full grid of docs/results/REPORT.md (`pimbot-rl reproduce --out FULL`).",
    "",
]


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m pimbot_rl.experiments.report.horizons --out ROOT [--write FILE]``."""
    p = argparse.ArgumentParser(prog="python -m pimbot_rl.experiments.report.horizons", description=__doc__)
    p.add_argument("--out", required=True, help="the runs' root of a many-seed quick grid")
    p.add_argument(
        "--learner", default="coupled", help="algorithm.incentive_update of the runs (default coupled)"
    )
    p.add_argument("--set-size", type=int, default=10)
    p.add_argument(
        "--full", default=None, help="the runs' root of a full-protocol grid: its verdicts get a column"
    )
    p.add_argument("--write", default=None, help="write the table (Markdown) here")
    args = p.parse_args(argv)
    lines = horizon_table(args.out, args.learner, set_size=args.set_size, full=args.full)
    text = "\n".join([*HEADER, *lines]) + "\n"
    if args.write:
        Path(args.write).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
