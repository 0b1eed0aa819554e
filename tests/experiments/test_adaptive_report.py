"""The report's adaptive section (issue 15): tables, claims and figures of the learned attacks."""

from __future__ import annotations

import pytest
from _common import fake_run as _fake_run

from pimbot_rl.experiments.grid import adaptive_grid, merge_jobs, paper_grid
from pimbot_rl.experiments.report import build_report

#: the synthetic runs are 1 000 episodes long: their claims are read at any length
pytestmark = pytest.mark.usefixtures("claims_at_any_length")


def test_adaptive_section_compares_learned_and_fixed_attacks(tmp_path):
    _fake_run(tmp_path, "lio", curve=lambda s, k: 9.0)
    _fake_run(tmp_path, "rnd", manipulation="random_incentive", curve=lambda s, k: 6.0)
    _fake_run(tmp_path, "pc", manipulation="partial_communication", curve=lambda s, k: 8.0)
    _fake_run(tmp_path, "li", manipulation="learned_incentive", curve=lambda s, k: 3.0)
    _fake_run(
        tmp_path,
        "li_ex",
        manipulation="learned_incentive",
        manipulation_args={"objective": "exploit", "lam": 0.5},
        curve=lambda s, k: 7.0,
    )
    _fake_run(tmp_path, "rp", manipulation="reverse_policy", curve=lambda s, k: 0.0)
    _fake_run(tmp_path, "lp", manipulation="learned_policy", curve=lambda s, k: 1.0)
    _fake_run(
        tmp_path, "li_ot", manipulation="learned_incentive", defence="outcome_trust", curve=lambda s, k: 9.0
    )
    _fake_run(tmp_path, "lio_ot", defence="outcome_trust", curve=lambda s, k: 9.0)
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    text = path.read_text()
    assert "Learned (adaptive) attacks" in text
    assert "| ER(2,1) | Learned incentive (harm_team) | 2 | 0.33 |" in text
    assert "| ER(2,1) | Learned incentive (exploit) | 2 | 0.78 |" in text  # its own row, never mixed
    by_text = {c.text.split(":")[1].strip()[:40]: c for c in claims if c.text.startswith("ER(2,1)")}
    li = next(c for c in claims if "learned incentive attack (harm_team)" in c.text)
    assert li.supported is True and "vs Random incentive 6.00" in li.evidence  # the more damaging fixed one
    lp = next(c for c in claims if "learned policy attack (harm_team)" in c.text)
    assert lp.supported is False  # reverse policy (0) does more damage than the learned policy (1)
    defence = next(c for c in claims if "defence outcome_trust" in c.text)
    assert defence.supported is True
    assert by_text  # ER(2,1) claims exist
    assert "| learned_incentive | 0.33 | 1.00 |" in text  # the defence table gains the learned attacks
    assert (tmp_path / "report" / "figures" / "adaptive.png").stat().st_size > 1000


def test_report_without_learned_runs_has_no_adaptive_section(tmp_path):
    _fake_run(tmp_path, "lio", curve=lambda s, k: 9.0)
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    assert "Learned (adaptive) attacks" not in path.read_text()
    assert not any("learned" in c.text for c in claims)
    assert not (tmp_path / "report" / "figures" / "adaptive.png").exists()


def test_adaptive_jobs_share_the_paper_grids_runs():
    """A job in both grids has one name and the same overrides (so its run is reused, not repeated)."""
    paper = {j.name: j for j in paper_grid(["er_2_1"], ["none"])}
    adaptive = adaptive_grid(["er_2_1", "ipd"])
    shared = [j for j in adaptive if j.name in paper]
    assert {j.name for j in shared} == {
        "er_2_1__none__sanity_bound__lio_reference",
        "er_2_1__none__contrast_trust__lio_reference",
        "er_2_1__random_incentive__none__lio_reference",
    }
    for j in shared:
        assert sorted(j.overrides) == sorted(paper[j.name].overrides)
    merged = merge_jobs(paper.values(), adaptive)
    assert len({j.name for j in merged}) == len(merged) == len(paper) + len(adaptive) - len(shared)
    names = {j.name for j in adaptive}
    assert (
        "ipd__learned_incentive__lio_reference" in names and "ipd__random_incentive__lio_reference" in names
    )
    assert "er_2_1__learned_policy__outcome_trust__lio_reference" in names
    assert not any(n.startswith("ipd__") and n.count("__") > 2 for n in names)  # defences: one room only


def test_reproduce_adaptive_lists_the_learned_jobs_once(capsys):
    from pimbot_rl.cli import main

    base = ["reproduce", "--list", "--rooms", "er_2_1", "--conditions", "none", "--no-baseline"]
    main(base)
    plain = {line.split()[0] for line in capsys.readouterr().out.strip().splitlines()}
    main([*base, "--adaptive"])
    lines = capsys.readouterr().out.strip().splitlines()
    names = [line.split()[0] for line in lines]
    assert len(names) == len(set(names))  # shared jobs appear once
    assert plain < set(names)
    assert not any("learned" in n for n in plain)
    assert {
        "er_2_1__learned_incentive__lio_reference",
        "er_2_1__learned_policy__outcome_trust__lio_reference",
        "er_2_1__none__outcome_trust__lio_reference",
    } <= set(names)
    li = next(line for line in lines if line.startswith("er_2_1__learned_incentive__lio_reference "))
    assert "manipulation=learned_incentive" in li and "n_seeds=10" in li
