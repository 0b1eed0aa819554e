"""Damaged run files never give a silent wrong result: the corruption matrix of ``_corruption.py``.

Each of truncate / cut the tail / delete / append garbage / flip a digit / empty / a list / a
directory, applied to each run file that ``resume``, ``evaluate`` and ``aggregate`` read, of a
partial and of a complete run, then that command: the outcome is an exact recovery or one
clean line naming the file, after which putting the file back lets the run finish exactly
(nothing lost). ``python _corruption.py`` runs every file under every command.
"""

from __future__ import annotations

import _corruption as cm
import pytest


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    root = tmp_path_factory.mktemp("bases")
    made = cm.make_bases(root)
    return made, cm.evaluations(made)


@pytest.mark.parametrize("case", cm.cases(full=False), ids=lambda c: "-".join(c))
def test_a_damaged_run_file_is_recovered_exactly_or_refused_in_one_line(tmp_path, bases, case):
    made, evaluated = bases
    outcome = cm.judge(case, tmp_path, made, evaluated)
    assert outcome in ("recovered", "refused"), outcome


def test_what_the_matrix_expects_of_the_files_a_resume_reads(tmp_path, bases):
    """Spot checks that the judge is not lenient: these must be refusals, these recoveries."""
    made, evaluated = bases
    refused = [
        ("partial", "eval.csv", "truncate_half", "resume"),  # rows before the checkpoint are gone
        ("complete", "eval.csv", "flip", "resume"),  # a number changed
        ("complete", "eval.csv", "delete", "aggregate"),  # "complete (0 rows)" before
        ("complete", "eval.csv", "truncate_tail", "aggregate"),  # a torn last row read as values
        ("complete", "checkpoint.pt", "flip", "resume"),
        ("complete", "config.yaml", "flip", "evaluate"),  # it no longer says what the checkpoint holds
    ]
    recovered = [
        ("partial", "eval.csv", "truncate_tail", "resume"),  # only rows past the checkpoint
        ("partial", "eval.csv", "garbage", "resume"),
        ("partial", "checkpoint.pt", "delete", "resume"),  # trained again from the start, exactly
        ("complete", "status.json", "delete", "resume"),
        ("complete", "config.yaml", "delete", "resume"),  # the checkpoint holds the config
    ]
    for i, case in enumerate(refused + recovered):
        outcome = cm.judge(case, tmp_path / str(i), made, evaluated)
        assert outcome == ("refused" if case in refused else "recovered"), (case, outcome)
