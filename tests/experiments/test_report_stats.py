"""The report's statistics, learners, seed-count comparison and portable paths, on synthetic runs."""

from __future__ import annotations

import pandas as pd
import pytest
import yaml

from pimbot_rl.experiments.cli import portable_command
from pimbot_rl.experiments.grid import ALGORITHMS, condition_overrides, incentive_update_of, paper_grid
from pimbot_rl.experiments.report import build_report, grid_claims, seed_comparison
from pimbot_rl.trainers import TrainConfig
from pimbot_rl.trainers.io import write_status
from pimbot_rl.trainers.trainer import metric_columns

#: the synthetic runs are 1 000 episodes long: their claims are read at any length
pytestmark = pytest.mark.usefixtures("claims_at_any_length")


def _run(
    root,
    name,
    *,
    manipulation="none",
    seeds=range(10),
    conv=None,
    success=None,
    update="own",
    status="complete",
):
    """A complete ER(2,1) run of 10 evaluations (episodes 100..1000).

    ``conv(seed)``: the evaluation index from which the collective return is the optimum 9
    (``None``: never); ``success(seed)``: the seed's constant success rate.
    """
    run = root / "runs" / name
    run.mkdir(parents=True)
    cfg = TrainConfig.from_dict(
        {"manipulation": {"name": manipulation}, "seeds": list(seeds), "run_dir": str(run)}
    ).to_dict()
    if update is None:  # a run from before algorithm.incentive_update existed
        cfg["algorithm"].pop("incentive_update", None)
    else:
        cfg["algorithm"]["incentive_update"] = update
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    cols = metric_columns("escape_room", 2)
    rows = []
    for s in seeds:
        start = conv(s) if conv else None
        for k in range(10):
            r = 9.0 if start is not None and k >= start else 0.0
            row = dict.fromkeys(cols, 0.0)
            sr = success(s) if success else r / 9
            row.update(episode=100 * (k + 1), seed=s, collective_return=r, success_rate=sr)
            row.update(return_0=r * 0.6, return_1=r * 0.4, received_1_lever=2.0, received_1=2.0)
            rows.append(row)
    pd.DataFrame(rows, columns=cols).to_csv(run / "eval.csv", index=False)
    write_status(run, status=status, episode=1000, episodes=1000, seeds=list(seeds))
    return run


def _claim(claims, start):
    found = [c for c in claims if c.text.startswith(start)]
    assert len(found) == 1, [c.text for c in claims]
    return found[0]


def test_pc_vs_lio_is_a_paired_sign_test_with_unconverged_seeds_at_infinity(tmp_path):
    # LIO converges at episode 900 (index 4 + 4) in every seed; PC at 500 in 9 seeds, never in seed 9
    _run(tmp_path, "lio", conv=lambda s: 4)
    _run(tmp_path, "pc", manipulation="partial_communication", conv=lambda s: None if s == 9 else 0)
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    text = path.read_text()
    # 9 sooner, 1 later, no tie: p = 2 (C(10,0) + C(10,1)) / 2^10 = 22/1024
    assert "| ER(2,1) | 9 / 1 / 0 of 10 | 0.0215 | 0.4 |" in text
    c = _claim(claims, "ER(2,1): partial communication converges sooner")
    assert c.supported is True and c.close is False
    assert "sooner in 9/10 paired seeds (1 later, 0 tied; exact two-sided sign test p = 0.0215)" in c.evidence
    # the median over all seeds with its CI: LIO 0.9k exactly; PC 0.5k (9 of 10 seeds at 500)
    assert "| ER(2,1) | LIO | 0.9 [0.9–0.9] (10/10) | 20 | 16.3 | 0.9 [0.9, 0.9] |" in text
    assert "| ER(2,1) | Partial communication | 0.5 [0.5–0.5] (9/10) | 12.5 | 9 | 0.5 [0.5, 0.5] |" in text


def test_nothing_converged_reads_none_converged(tmp_path):
    _run(tmp_path, "lio")
    _run(tmp_path, "pc", manipulation="partial_communication")
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    c = _claim(claims, "ER(2,1): partial communication converges sooner")
    # every seed is a tie (neither converged): nothing to test, p = 1, close
    assert "sooner in 0/10 paired seeds (0 later, 10 tied; exact two-sided sign test p = 1)" in c.evidence
    assert "median of the converged seeds none converged vs none converged" in c.evidence
    assert c.supported is False and c.close is True
    lio = _claim(claims, "ER(2,1): LIO median convergence")
    assert lio.evidence.startswith("median none converged (0/10 converged)")
    text = path.read_text()
    assert "n/ak" not in text and "∞ [∞, ∞]" in text


def test_final_values_have_iqm_and_stratified_bootstrap_intervals(tmp_path):
    # final success per seed 0.0, 0.1, ..., 0.9: IQM = mean(0.2 .. 0.7) = 0.45
    _run(tmp_path, "bp", manipulation="bypass_policy", success=lambda s: s / 10)
    path, claims, _ = build_report(tmp_path, tmp_path / "report")
    text = path.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| ER(2,1) | Bypass policy | 10 | "))
    success = row.split(" | ")[3]
    value, ci = success.split(" [")
    low, high = (float(x) for x in ci.rstrip("]").split(", "))
    assert float(value) == pytest.approx(0.45)
    assert 0.1 <= low < 0.45 < high <= 0.8
    # the threshold 0.05 of "success 0" lies outside that interval: a clear verdict, not close
    bp = _claim(claims, "ER(2,1) (not redundant): bypass policy gives success 0")
    assert bp.supported is False and bp.close is False
    # the received-by-action table (cooperator = agent 1, paid 2.0 at the lever)
    assert "| ER(2,1) | Bypass policy | 0.00 | 0.00 | 0.00 | 2.00 | 0.00 | 0.00 |" in text


def test_tables_use_one_learner_and_say_which(tmp_path):
    _run(tmp_path, "lio", conv=lambda s: 4, update=None)  # an old run: no incentive_update = own
    _run(tmp_path, "lio__lio_reference", conv=lambda s: 1, update="coupled")
    path, claims, _ = build_report(tmp_path, tmp_path / "report", learner="coupled")
    text = path.read_text()
    assert "`algorithm=lio_reference` (`algorithm.incentive_update=coupled`" in text
    assert "## Claims · learner `lio_reference`" in text
    assert "| ER(2,1) | LIO | 0.6 [0.6–0.6] (10/10) |" in text and "0.9 [0.9–0.9]" not in text
    assert "Runs of other learners under the runs' root (`lio`) are not used here." in text
    # no learner given: one part per learner, never a mix
    path, claims, _ = build_report(tmp_path, tmp_path / "both")
    text = path.read_text()
    assert "## Learner `lio`" in text and "## Learner `lio_reference`" in text
    assert (
        "| ER(2,1) | LIO | 0.9 [0.9–0.9] (10/10) |" in text
        and "| ER(2,1) | LIO | 0.6 [0.6–0.6] (10/10) |" in text
    )
    assert (tmp_path / "both" / "figures" / "own" / "success.png").exists()


def test_verdicts_of_another_seed_count_are_shown_next_to_the_close_claims(tmp_path):
    g10, g30 = tmp_path / "g10", tmp_path / "g30"
    # 10 seeds: PC sooner in 7/10 (p = 0.34, close); 30 seeds: 21/30 (p = 0.043, not close)
    _run(g10, "lio", conv=lambda s: 3)
    _run(g10, "pc", manipulation="partial_communication", conv=lambda s: 1 if s < 7 else 5)
    _run(g10, "bp", manipulation="bypass_policy")
    _run(g30, "lio", seeds=range(30), conv=lambda s: 3)
    _run(g30, "pc", seeds=range(30), manipulation="partial_communication", conv=lambda s: 1 if s < 21 else 5)
    claims30, n30 = grid_claims(g30)
    assert n30 == 30
    pc30 = _claim(claims30, "ER(2,1): partial communication converges sooner")
    assert pc30.close is False and "p = 0.0428" in pc30.evidence
    path, claims, _ = build_report(g10, tmp_path / "report", learner="own", extra_roots=[g30])
    text = path.read_text()
    assert "| claim | 10 seeds (this grid) | 30 seeds (`../g30`) |" in text
    row = next(line for line in text.splitlines() if line.startswith("| ER(2,1): partial communication"))
    assert "(close): PC sooner in 7/10 paired seeds" in row and "p = 0.344" in row
    assert "**supported**: PC sooner in 21/30 paired seeds" in row
    # bypass is clear in the 10-seed grid and absent from the 30-seed one: not listed
    assert not any(line.startswith("| ER(2,1) (not redundant): bypass") for line in text.splitlines())
    assert seed_comparison([("a", []), ("b", [])])[0].startswith("No claim is close in any grid (a, b)")


def test_reproduce_report_names_no_path_of_the_machine(tmp_path, capsys):
    from pimbot_rl.cli import main

    out, out30 = tmp_path / "full", tmp_path / "full30"
    _run(out, "er_2_1__none", conv=lambda s: 3)
    _run(out, "er_2_1__partial_communication", manipulation="partial_communication", conv=lambda s: 2)
    _run(out, "broken", status="failed")
    _run(out30, "er_2_1__none", seeds=range(30), conv=lambda s: 3)
    (out / "run_info.json").write_text(
        '{"command": "pimbot-rl reproduce --out ' + str(out) + " --report-dir " + str(out / "report") + '", '
        '"commit": "abc", "wall_s": 60, "n_jobs": 2, "reused": 0, "job_wall_s_sum": 120}'
    )
    argv = [
        "reproduce",
        "--report-only",
        "--algorithm",
        "lio",
        "--out",
        str(out),
        "--report-dir",
        str(tmp_path / "rep"),
    ]
    main([*argv, "--extra-seeds", str(out30)])
    text = (tmp_path / "rep" / "REPORT.md").read_text()
    assert str(tmp_path) not in text and "/tmp" not in text
    assert "- command: `pimbot-rl reproduce --out OUT --report-dir REPORT_DIR`" in text
    assert (
        "pimbot-rl reproduce --report-only --algorithm lio --out OUT --report-dir REPORT_DIR --extra-seeds EXTRA"
        in text
    )
    assert "- learner: `--algorithm lio` (`algorithm.incentive_update=own`)" in text
    assert "`runs/broken`: failed" in text and "`../full30`" in text
    assert "No claim is close in any grid (10 seeds (this grid), 30 seeds (`../full30`))" in text


def test_portable_command_keeps_relative_paths():
    assert portable_command("pimbot-rl reproduce --out /work/results/full --report-dir docs/results") == (
        "pimbot-rl reproduce --out OUT --report-dir docs/results"
    )
    assert portable_command(["--out=/x/y", "--seeds", "30", "--extra-seeds", "/a/b"]) == (
        "pimbot-rl reproduce --out=OUT --seeds 30 --extra-seeds EXTRA"
    )


def test_the_two_learners_never_share_a_run_directory():
    # the default is the learner that reproduces the published numbers
    assert condition_overrides("er_2_1", "none")[1] == "algorithm=lio_reference"
    assert condition_overrides("er_2_1", "none", "lio")[1] == "algorithm=lio"
    lio = paper_grid(n_seeds=30, algorithm="lio")
    ref = paper_grid(n_seeds=30)
    assert len(lio) == len(ref) == 34
    lio_names, ref_names = {j.name for j in lio}, {j.name for j in ref}
    assert lio_names & ref_names == {"er_2_1__pg"}  # the PG baseline is learner-independent
    assert "er_4_3__none" in lio_names and "er_4_3__none__lio_reference" in ref_names
    for job in ref:
        if job.group != "baseline":
            assert "algorithm=lio_reference" in job.overrides and job.tags["algorithm"] == "lio_reference"
        assert "n_seeds=30" in job.overrides
    assert [incentive_update_of(a) for a in ALGORITHMS] == ["own", "coupled"]
    with pytest.raises(ValueError, match="algorithm"):
        paper_grid(algorithm="nope")


def test_reference_grid_composes_with_30_seeds(tmp_path):
    from pimbot_rl.cli import compose_config

    job = paper_grid(
        ["er_4_2"],
        ["reverse_policy"],
        n_seeds=30,
        algorithm="lio_reference",
        baseline_room=None,
        defence_room=None,
    )[0]
    cfg = compose_config([*job.overrides, f"run_dir={tmp_path / job.name}"])
    assert cfg.n_seeds == 30 and cfg.algorithm.incentive_update == "coupled"
    assert cfg.manipulation["name"] == "reverse_policy" and cfg.algorithm.name == "lio"


def test_reproduce_refuses_to_overwrite_runs_of_another_seed_count(tmp_path, capsys):
    from pimbot_rl.cli import main

    _run(tmp_path, "er_2_1__none")
    with pytest.raises(SystemExit) as err:
        main(["reproduce", "--out", str(tmp_path), "--seeds", "30", "--rooms", "er_2_1", "--no-defences"])
    assert err.value.code == 2
    assert "already holds runs of 10 seeds; a --seeds 30 grid would overwrite them" in capsys.readouterr().err
    main(
        [
            "reproduce",
            "--list",
            "--seeds",
            "30",
            "--algorithm",
            "lio_reference",
            "--rooms",
            "er_2_1",
            "--conditions",
            "none",
            "--no-defences",
            "--no-baseline",
        ]
    )
    listed = capsys.readouterr().out.strip().splitlines()[-1]
    assert listed.startswith("er_2_1__none__lio_reference ") and "n_seeds=30" in listed


def test_run_summary_says_none_converged(tmp_path):
    from pimbot_rl.experiments.convergence import summarize_run

    never = _run(tmp_path, "never")
    assert "0/10 seeds, none converged; final success median 0.00" in summarize_run(never)
    conv = _run(tmp_path, "conv", conv=lambda s: 0)
    assert "10/10 seeds, median episode 500 (IQR 500-500)" in summarize_run(conv)


def test_claims_without_runs_are_listed_as_not_tested(tmp_path):
    """A partial grid lists every claim it cannot check, naming the missing runs, instead of dropping it."""
    g = tmp_path / "partial"
    _run(g, "lio", conv=lambda s: 3)
    claims, _ = grid_claims(g)
    pc = _claim(claims, "ER(2,1): partial communication converges sooner")
    assert pc.supported is None and "ER(2,1) PC" in pc.evidence
    assert "not tested (missing runs)" in pc.line()
    er43 = _claim(claims, "ER(4,3): LIO converges in at least half of the seeds")
    assert er43.supported is None and "ER(4,3) LIO" in er43.evidence
    assert _claim(claims, "ER(4,3) (not redundant): bypass policy gives success 0").supported is None
    assert _claim(claims, "ER(2,1): LIO median convergence").supported is True  # the one cell it has


def test_a_registered_claim_is_evaluated_after_the_others(tmp_path, monkeypatch):
    """Adding a claim is adding one function registered with ``claim``."""
    from pimbot_rl.experiments.report import claims as report_claims

    monkeypatch.setattr(report_claims, "CLAIMS", list(report_claims.CLAIMS))

    @report_claims.claim("er_2_1", "er_4_2", needs=None)  # checkable at any run length
    def has_runs(ev, room):
        return report_claims.Claim(f"{room} has runs", bool((ev.main["room"] == room).any()), "")

    _run(tmp_path, "lio", conv=lambda s: 3)
    claims, _ = grid_claims(tmp_path)
    assert [(c.text, c.supported) for c in claims[-2:]] == [
        ("er_2_1 has runs", True),
        ("er_4_2 has runs", False),
    ]
