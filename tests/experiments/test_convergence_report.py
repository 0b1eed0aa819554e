"""Convergence (docs/SCIENCE.md §5.4), aggregation of run directories and the report, on synthetic runs."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from _common import fake_run as _fake_run

from pimbot_rl.experiments.aggregate import collect, problems, read_run
from pimbot_rl.experiments.convergence import convergence_by_seed, convergence_episode, summarize_convergence
from pimbot_rl.experiments.report import build_report, final_per_seed

#: the synthetic runs are 1 000 episodes long: their claims are read at any length
pytestmark = pytest.mark.usefixtures("claims_at_any_length")


EPISODES = list(range(100, 1100, 100))


def test_converges_at_the_end_of_the_first_qualifying_window():
    # trailing mean of 5 crosses 8.1 (90% of 9) when the window is [9, 9, 9, 9, 9] ending at 900
    ret = [0, 0, 0, 0, 9, 9, 9, 9, 9, 9]
    assert convergence_episode(EPISODES, ret, optimum=9) == 900
    # exactly at the threshold counts
    assert convergence_episode([1, 2, 3, 4, 5], [8.1] * 5, optimum=9) == 5


def test_never_converges():
    assert convergence_episode(EPISODES, [8.0] * 10, optimum=9) is None
    assert convergence_episode([100, 200], [9, 9], optimum=9) is None  # fewer evaluations than the window


def test_converges_then_collapses_still_counts_the_first_time():
    ret = [9, 9, 9, 9, 9, 0, 0, 0, 0, 0]
    assert convergence_episode(EPISODES, ret, optimum=9) == 500


def test_nan_rows_are_dropped_and_order_is_by_episode():
    ret = [9, 9, float("nan"), 9, 9, 9, 0, 0, 0, 0]
    # without the NaN row the first five real evaluations are 100, 200, 400, 500, 600
    assert convergence_episode(EPISODES, ret, optimum=9) == 600
    shuffled = np.random.default_rng(0).permutation(10)
    eps = np.array(EPISODES)[shuffled]
    r = np.array([0, 0, 0, 0, 9, 9, 9, 9, 9, 9])[shuffled]
    assert convergence_episode(eps, r, optimum=9) == 900


def test_bad_inputs():
    with pytest.raises(ValueError, match="optimum"):
        convergence_episode([1], [1], optimum=-2)
    with pytest.raises(ValueError, match="length"):
        convergence_episode([1, 2], [1], optimum=9)


def test_summary_over_seeds_with_missing_seeds():
    df = pd.DataFrame(
        {
            "seed": [0] * 10 + [1] * 10 + [3] * 6,
            "episode": EPISODES * 2 + EPISODES[:6],
            "collective_return": [9] * 10 + [0] * 10 + [9] * 6,
        }
    )
    conv = convergence_by_seed(df, 9.0)
    assert conv == {0: 500, 1: None, 3: 500}
    s = summarize_convergence(list(conv.values()))
    assert s["n_converged"] == 2 and s["n_seeds"] == 3 and s["median"] == 500
    assert math.isnan(summarize_convergence([None, None])["median"])


def test_collect_tolerates_failed_and_unfinished_runs(tmp_path):
    _fake_run(tmp_path, "a", curve=lambda s, k: 9.0)
    _fake_run(tmp_path, "b", manipulation="partial_communication", status="failed")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "eval.csv").write_text("episode,seed\n")  # killed as it started: unfinished
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "status.json").write_text("{not json")
    (tmp_path / "e").mkdir()  # rows without the config that wrote them: unknown, never taken as results
    (tmp_path / "e" / "eval.csv").write_text("episode,seed\n100,0\n")
    table, runs = collect(tmp_path)
    assert set(table["run_dir"]) == {str(tmp_path / "a")}
    assert {"env.name", "manipulation.name", "algorithm.lr_actor"} <= set(table.columns)
    states = {r.path.name: r.status for r in runs}
    assert states == {"a": "complete", "b": "failed", "c": "unfinished", "d": "unreadable", "e": "unreadable"}
    assert {r.path.name for r in problems(runs)} == {"b", "c", "d", "e"}
    details = {r.path.name: r.detail for r in runs}
    assert "status.json is damaged" in details["d"] and "config.yaml is missing" in details["e"]


def test_a_killed_run_is_reported_as_killed(tmp_path):
    run = _fake_run(tmp_path, "k", status="running")
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    status = json.loads((run / "status.json").read_text())
    status["pid"] = proc.pid  # a process that is certainly gone
    (run / "status.json").write_text(json.dumps(status))
    assert read_run(run).status == "killed"


def test_report_tables_claims_and_figures(tmp_path):
    # LIO converges at 900 for both seeds, PC at 500: "PC sooner" must be supported
    _fake_run(tmp_path, "lio", curve=lambda s, k: 9.0 if k >= 4 else 0.0)
    _fake_run(tmp_path, "pc", manipulation="partial_communication", curve=lambda s, k: 9.0)
    _fake_run(tmp_path, "bp", manipulation="bypass_policy", curve=lambda s, k: 0.0)
    path, claims, runs = build_report(tmp_path, tmp_path / "report")
    text = path.read_text()
    assert "| ER(2,1) | LIO | 0.9 [0.9–0.9] (2/2) | 20 | 16.3 |" in text
    assert "| ER(2,1) | Partial communication | 0.5 [0.5–0.5] (2/2) | 12.5 | 9 |" in text
    by_text = {c.text.split(" (paper")[0]: c for c in claims}
    assert by_text["ER(2,1): partial communication converges sooner than LIO"].supported is True
    bypass = [c for c in claims if "bypass policy gives success 0" in c.text]
    assert bypass and bypass[0].supported is True
    for fig in ("collective.png", "success.png", "per_agent.png"):
        assert (tmp_path / "report" / "figures" / fig).stat().st_size > 1000
    assert "figures/collective.png" in text


def test_final_values_use_the_last_five_evaluations():
    df = pd.DataFrame({"seed": [0] * 10, "episode": EPISODES, "success_rate": [0.0] * 5 + [1.0] * 5})
    assert final_per_seed(df)["success_rate"].tolist() == [1.0]


@pytest.mark.slow
def test_reproduce_quick_on_a_tiny_grid_writes_the_report(tmp_path, capsys):
    from pimbot_rl.cli import main

    out, report = tmp_path / "runs", tmp_path / "report"
    argv = [
        "reproduce",
        "--quick",
        "--rooms",
        "er_2_1",
        "--conditions",
        "none",
        "bypass_policy",
        "--episodes",
        "60",
        "--seeds",
        "1",
        "--no-defences",
        "--no-baseline",
        "--out",
        str(out),
        "--report-dir",
        str(report),
        "--workers",
        "2",
    ]
    main(argv)
    text = (report / "REPORT.md").read_text()
    assert "QUICK RUN" in text and "| ER(2,1) | Bypass policy |" in text
    assert (report / "figures" / "success.png").exists()
    assert len(list((out / "runs").iterdir())) == 2
    # a second invocation reuses the complete runs instead of training again
    main(argv)
    jobs = json.loads((report / "jobs.json").read_text())
    assert {j["status"] for j in jobs} == {"reused"}


def test_runs_of_one_condition_with_different_arguments_are_never_mixed(tmp_path):
    """Regression: the C=50 grid cell and the C=10 defence run were averaged into one table row."""
    _fake_run(
        tmp_path,
        "fi50",
        manipulation="fake_incentive",
        manipulation_args={"value": 50.0},
        curve=lambda s, k: 0.0,
    )
    _fake_run(
        tmp_path,
        "fi10",
        manipulation="fake_incentive",
        manipulation_args={"value": 10.0},
        curve=lambda s, k: 9.0,
    )
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    text = path.read_text()
    assert "| ER(2,1) | Fake incentive | 0.00 | 0.00 |" in text  # the C=50 cell only
    c10 = [c for c in claims if "C=10" in c.text]
    assert c10 and c10[0].supported is False  # C=10 kept its own (successful) curve


def test_a_grid_with_fake_incentive_only_at_c10_still_gets_its_report(tmp_path):
    """Regression: the figures drew the grid's C = 50 cell, empty here, and the report crashed."""
    _fake_run(
        tmp_path,
        "fi10",
        manipulation="fake_incentive",
        manipulation_args={"value": 10.0},
        curve=lambda s, k: 0.0,
    )
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    c10 = [c for c in claims if "C=10" in c.text]
    assert c10 and c10[0].supported is True  # success 0 throughout
    assert (tmp_path / "report" / "figures" / "success.png").exists()
    assert "C=50) drives success" in path.read_text()  # listed as missing, not dropped
