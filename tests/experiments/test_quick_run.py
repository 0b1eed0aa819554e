"""The first run (``reproduce --quick``): its grid, claims it is too short for, and the horizons behind them."""

from __future__ import annotations

import pytest
from _common import fake_run

from pimbot_rl.experiments.report import build_report
from pimbot_rl.experiments.report.claims import NEEDS
from pimbot_rl.experiments.report.horizons import horizon, horizon_table, seed_sets, verdicts
from pimbot_rl.experiments.reproduce import PAPER_EPISODES, QUICK

BP = ("idle_adversary", ("bypass_policy", "er_2_1"))


def _bp_grid(root, every=100, seeds=(0, 1)):
    """ER(2,1) under bypass policy: success 0 throughout (the claim holds at any length)."""
    return fake_run(root, "bp", manipulation="bypass_policy", seeds=seeds, every=every)


def test_a_claim_on_runs_shorter_than_it_needs_is_not_checked_here(tmp_path, monkeypatch):
    _bp_grid(tmp_path)  # 10 evaluations, every 100 episodes: the runs are 1000 episodes long
    monkeypatch.setitem(NEEDS, BP, 5000)
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    (bp,) = [c for c in claims if c.key == BP]
    assert bp.supported is None and not bp.checked and not bp.missing_runs
    assert "not checked here" in bp.line() and "5.0k" in bp.line() and "1.0k" in bp.line()
    assert "not supported" not in bp.line()
    assert "not checked here" in path.read_text()
    # long enough: the same runs get their verdict
    monkeypatch.setitem(NEEDS, BP, 1000)
    (bp,) = [c for c in build_report(tmp_path, tmp_path / "r2")[1] if c.key == BP]
    assert bp.supported is True and bp.not_checked is None


def test_a_claim_without_runs_is_still_missing_runs_not_unchecked(tmp_path):
    _bp_grid(tmp_path)
    claims = build_report(tmp_path, tmp_path / "report")[1]
    fi = [c for c in claims if c.key and c.key[0] == "fake_incentive_stops_success"]
    assert fi and all(c.missing_runs and "missing runs" in c.line() for c in fi)


def test_every_horizon_is_a_positive_length_within_the_paper_protocol():
    assert NEEDS, "the report applies no horizon"
    assert all(0 < n <= PAPER_EPISODES for n in NEEDS.values())


def test_the_quick_grid_is_the_paper_protocol_for_er21_and_the_ipd(capsys):
    from pimbot_rl.cli import main

    main(["reproduce", "--quick", "--list", "--out", "unused"])
    jobs = dict(line.split(" ", 1) for line in capsys.readouterr().out.strip().splitlines())
    rooms = {j.split("__")[0] for j in jobs}
    assert rooms == set(QUICK["rooms"]) == {"er_2_1", "ipd"}
    for room in QUICK["rooms"]:
        for cond in ("none", "partial_communication", "fake_incentive", "bypass_policy", "reverse_policy"):
            assert f"{room}__{cond}__lio_reference" in jobs
    (defence,) = QUICK["defences"]
    assert f"er_2_1__fake_incentive__{defence}__lio_reference" in jobs
    assert f"er_2_1__none__{defence}__lio_reference" in jobs
    assert "er_2_1__pg" in jobs and len(jobs) == 13
    assert all(
        f"n_seeds={QUICK['n_seeds']}" in o and f"episodes={QUICK['episodes']}" in o for o in jobs.values()
    )
    assert QUICK["n_seeds"] == 10  # the paper's seed count


def test_reproduce_refuses_zero_episodes():
    from pimbot_rl.cli import main

    with pytest.raises(SystemExit) as err:
        main(["reproduce", "--quick", "--episodes", "0", "--list"])
    assert err.value.code == 2


def test_seed_sets_and_horizon_of_a_claim_that_settles_late():
    assert horizon({1000: [False] * 10, 2000: [True] * 9 + [False], 3000: [True] * 10}) == (2000, True)
    # one length in between below 9/10: the horizon is after it
    assert horizon({1000: [True] * 10, 2000: [True] * 8 + [False] * 2, 3000: [True] * 10}) == (3000, True)
    assert horizon({1000: [None, None]}) == (None, None)


def test_horizon_table_reads_disjoint_seed_sets_of_truncated_runs(tmp_path):
    # 20 seeds = 2 sets; success 0 until evaluation 5 then success 1 (LIO): BP stays at 0
    fake_run(tmp_path, "bp", manipulation="bypass_policy", seeds=range(20), every=1000)
    fake_run(tmp_path, "lio", seeds=range(20), every=1000, curve=lambda s, k: 9.0 if k >= 5 else 0.0)
    from pimbot_rl.experiments.aggregate import collect
    from pimbot_rl.experiments.report.cells import for_learner, label_runs

    t = for_learner(label_runs(collect(tmp_path)[0]), "own")
    assert [len(s["seed"].unique()) for s in seed_sets(t, 10)] == [10, 10]
    found = verdicts(t, [1000, 5000, 10000])
    bp = found["ER(2,1) (not redundant): bypass policy gives success 0"]
    assert bp == {1000: [True, True], 5000: [True, True], 10000: [True, True]}
    lines = horizon_table(tmp_path, "own", lengths=[1000, 5000, 10000])
    assert "2 disjoint sets of 10 seeds" in lines[0]
    row = next(line for line in lines if line.startswith("| ER(2,1) (not redundant): bypass"))
    assert "| 2/2 | 2/2 | 2/2 | supported | 1k |" in row


def test_a_quick_report_counts_the_claims_whose_runs_it_does_not_train(tmp_path):
    _bp_grid(tmp_path, every=2500)  # 25 000 episodes: BP's claim is checked
    full = build_report(tmp_path, tmp_path / "full")[0].read_text()
    path, claims, _ = build_report(tmp_path, tmp_path / "quick", omit_missing=True)
    quick = path.read_text()
    missing = sum(c.missing_runs for c in claims)
    assert missing > 0 and "not tested (missing runs)" in full
    assert "not tested (missing runs)" not in quick
    assert f"{missing} more claim(s) need rooms or cells this run does not train" in quick
    assert "ER(2,1) (not redundant): bypass policy gives success 0 — **supported**" in quick


def test_the_quick_run_is_long_enough_for_every_measured_horizon_of_its_rooms():
    """Lowering QUICK's episodes below a measured horizon would silently uncheck that claim."""
    from pimbot_rl.experiments.report.claims import claim_room

    measured = {k: n for k, n in NEEDS.items() if n < PAPER_EPISODES and claim_room(k[1]) in QUICK["rooms"]}
    assert measured, "no claim of the quick rooms has a measured horizon"
    assert all(n <= QUICK["episodes"] for n in measured.values()), measured
