"""Bad input is one line that names the problem, and a refused command leaves the run directory as it was.

The cases of issue 25's attack that were tracebacks, a segfault or silently accepted: bounds on
threads, seeds, network sizes, episodes and workers (each with its reason); ``evaluate`` on
damaged or mismatched files; ``aggregate`` on damaged files and an output it cannot write; the
exit code of a failed packed job. And what a refused command must not do: rewrite ``.hydra/``,
create ``cli.log``, or replace results whose configuration is unknown; what resume and
overwrite do with the loggers' files.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from _corruption import cli, one_clean_line

from pimbot_rl.trainers import limits

RUN = [
    "env=er_2_1",
    "n_seeds=2",
    "episodes=20",
    "eval_every=5",
    "n_eval=2",
    "checkpoint_every=10",
    "progress=false",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("trained") / "run"
    code, _, err = cli(["train", *RUN, f"run_dir={run}"])
    assert code == 0, err
    return run


def _snapshot(run: Path) -> dict[str, bytes]:
    """Every file of a run directory (the lock file, which holds its last holder's pid, aside)."""
    return {
        str(p.relative_to(run)): p.read_bytes()
        for p in sorted(run.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


# --------------------------------------------------------------------------- train: bounds
@pytest.mark.parametrize(
    "overrides,needle",
    [
        (["threads=100000"], "threads: at most 256"),  # was a segfault (exit 139), status left "running"
        (["threads=5000"], "threads: at most 256"),  # was thousands of threads, a load of ~800
        (["n_seeds=2000000"], "n_seeds: at most 1000000"),
        (["algorithm.policy_hidden=[100000]"], "at most 64 layers of at most 65536 units"),
        (
            [
                "algorithm.incentive_hidden=[8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8,8]"
            ],
            "at most 64 layers",
        ),
        (["episodes=1180591620717411303424"], "episodes: at most 2**32"),  # 2**70 was accepted
        (["seeds=[0,18446744073709551616]"], "is outside [-2**62, 2**62 - 1]"),  # 2**64 was seed 0 again
        (["seed=4611686018427387903", "n_seeds=2"], "go past 2**62 - 1"),
        (["n_eval=10000000"], "n_eval: at most 10**6"),
        (["env.max_steps=10000000"], "env.max_steps: at most 10**6"),
        (["env.n_agents=5000", "env.min_at_lever=1"], "env.n_agents: at most 1024"),
    ],
)
def test_out_of_bounds_settings_are_one_line_with_the_reason(tmp_path, overrides, needle):
    code, _, err = cli(["train", *RUN, *overrides, f"run_dir={tmp_path / 'run'}"])
    assert code == 2 and one_clean_line(err) and needle in err, err
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_more_threads_than_cores_is_refused_where_the_run_trains(tmp_path):
    threads = limits.usable_cores() + 1
    code, _, err = cli(["train", *RUN, f"threads={threads}", f"run_dir={tmp_path / 'run'}"])
    assert code == 2 and one_clean_line(err) and "threads" in err and "core(s)" in err, err


def test_networks_too_big_for_the_memory_are_refused_before_they_are_built(tmp_path):
    """Bug (fixed): a traceback from torch's allocator, or the machine swapping for minutes."""
    code, _, err = cli(["train", *RUN, "algorithm.policy_hidden=[60000,60000]", f"run_dir={tmp_path / 'r'}"])
    assert code == 2 and one_clean_line(err) and "GiB are available; use fewer seeds" in err, err


def test_a_run_whose_random_streams_would_repeat_is_refused_after_one_iteration(tmp_path):
    code, _, err = cli(
        ["train", *RUN, "episodes=4294967295", "eval_every=1000000000", f"run_dir={tmp_path / 'r'}"]
    )
    assert code == 2 and one_clean_line(err) and "repeat after 2**32 draws" in err, err
    assert json.loads((tmp_path / "r" / "status.json").read_text())["status"] == "failed"


def test_distinct_large_seeds_are_distinct_runs(tmp_path):
    """Bug (fixed): seeds 0 and 2**64 gave two identical runs; the largest seeds allowed do not."""
    top = 2**62 - 1
    code, _, err = cli(["train", *RUN, f"seeds=[{top - 1},{top}]", "episodes=5", f"run_dir={tmp_path / 'r'}"])
    assert code == 0, err
    import pandas as pd

    df = pd.read_csv(tmp_path / "r" / "eval.csv")
    a, b = (df[df.seed == s].drop(columns="seed").reset_index(drop=True) for s in (top - 1, top))
    assert not a.equals(b)


def test_a_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch):
    """Bug (fixed): ``ulimit -f 200`` gave a 58-line traceback ending ``OSError: [Errno 27] File too large``."""
    import errno
    import os

    from pimbot_rl import runfiles

    real = os.write
    calls = {"n": 0}

    def full(fd, data):
        calls["n"] += 1
        if calls["n"] > 3:  # a few rows fit, then the disk is full
            raise OSError(errno.EFBIG, "File too large")
        return real(fd, data)

    monkeypatch.setattr(runfiles.os, "write", full)
    code, _, err = cli(["train", *RUN, f"run_dir={tmp_path / 'r'}"])
    monkeypatch.undo()
    assert code == 1 and one_clean_line(err), err
    assert "File too large" in err and str(tmp_path / "r" / "eval.csv") in err, err
    assert json.loads((tmp_path / "r" / "status.json").read_text())["status"] == "failed"


# --------------------------------------------------------------------------- evaluate
@pytest.mark.parametrize(
    "content,needle",
    [
        (b"[1, 2]\n", "config.yaml is damaged (it holds a list"),
        (b"\x00\xff\xfe", "config.yaml is damaged"),
        (b"env: [\n", "config.yaml is damaged"),
        (b"env: {n_agents: x}\n", "config.yaml is damaged (env.n_agents: expected an integer"),
        (b"bogus: 1\n", "config.yaml is damaged (unknown config field(s) bogus"),
        (b"", "config.yaml is damaged (it holds a NoneType"),
        (b"seed: !!python/object/apply:os.system ['true']\n", "config.yaml is damaged"),
        (
            b"episodes: 20\nalgorithm: {gamma: 0.5}\n",
            "disagree on",
        ),  # parses, but is not the checkpoint's run
    ],
)
def test_evaluate_on_a_damaged_config_is_one_line(tmp_path, trained, content, needle):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    (run / "config.yaml").write_bytes(content)
    code, _, err = cli(["evaluate", str(run)])
    assert code == 1 and one_clean_line(err) and needle in err, err


def test_evaluate_without_config_or_checkpoint_is_one_line(tmp_path, trained):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    (run / "config.yaml").unlink()
    code, _, err = cli(["evaluate", str(run)])
    assert code == 1 and one_clean_line(err) and "config.yaml is missing" in err, err
    shutil.copy2(trained / "config.yaml", run / "config.yaml")
    (run / "checkpoint.pt").unlink()
    code, _, err = cli(["evaluate", str(run)])
    assert code == 1 and one_clean_line(err) and "checkpoint.pt does not exist" in err, err


@pytest.mark.parametrize(
    "args,code,needle",
    [
        (["env=er_5_9"], 2, "Could not find 'env/er_5_9'"),
        (["env.max_steps=-1"], 2, "env.max_steps: must be >= 1"),
        (["env=ipd"], 2, "the same agents and game"),
        (["n_eval=0"], 2, "n_eval=<int in [1, 1000000]>"),
        (["n_eval=abc"], 2, "n_eval=<int in [1, 1000000]>"),
        (["seed=3"], 2, "evaluate accepts env="),
        (["--json", "/nonexistent/x.json"], 1, "the directory /nonexistent does not exist"),
        (["--bogus"], 2, "unrecognized arguments: --bogus"),
    ],
)
def test_evaluate_with_bad_arguments_is_one_line(trained, args, code, needle):
    got, _, err = cli(["evaluate", str(trained), *args])
    assert got == code and one_clean_line(err) and needle in err, err


def test_evaluate_of_a_missing_directory_is_one_line(tmp_path):
    code, _, err = cli(["evaluate", str(tmp_path / "nothing")])
    assert code == 1 and one_clean_line(err) and "is not a directory" in err, err


# --------------------------------------------------------------------------- aggregate
@pytest.mark.parametrize(
    "name,content,needle",
    [
        ("status.json", b"\x00\x01\xff", "status.json is damaged"),
        ("status.json", b"[1]", "status.json is damaged (it holds a list"),
        ("eval.csv", b"a,b,c\n1,2,3\n", "eval.csv"),
        ("config.yaml", b"[1]\n", "config.yaml is damaged (it holds a list"),
        ("config.yaml", None, "config.yaml is missing"),
    ],
)
def test_aggregate_lists_a_damaged_run_as_unreadable(tmp_path, trained, name, content, needle):
    run = tmp_path / "sweep" / "run"
    shutil.copytree(trained, run)
    if content is None:
        (run / name).unlink()
    else:
        (run / name).write_bytes(content)
    code, out, err = cli(["aggregate", str(tmp_path / "sweep")])
    assert code == 1 and "Traceback" not in err, err
    line = next(ln for ln in out.splitlines() if "UNREADABLE" in ln)
    assert needle in line, out


def test_aggregate_with_garbage_rows_keeps_none_of_them(tmp_path, trained):
    run = tmp_path / "sweep" / "run"
    shutil.copytree(trained, run)
    with open(run / "eval.csv", "a") as f:
        f.write("x,y\n20,0,oops\n")
    code, out, _ = cli(["aggregate", str(tmp_path / "sweep")])
    assert code == 1 and "0 complete" in out and "UNREADABLE" in out, out


def test_aggregate_that_cannot_write_is_one_line(tmp_path, trained):
    shutil.copytree(trained, tmp_path / "sweep" / "run")
    (tmp_path / "file").write_text("")
    code, _, err = cli(["aggregate", str(tmp_path / "sweep"), "--out", str(tmp_path / "file" / "t.csv")])
    assert code == 1 and one_clean_line(err) and "cannot write the table" in err, err


# --------------------------------------------------------------------------- reproduce, launchers
@pytest.mark.parametrize(
    "args,needle",
    [
        (["--workers", "-1"], "--workers: must be in [1, 1024]"),
        (["--workers", "0"], "--workers: must be in [1, 1024]"),
        (["--seeds", "0"], "--n-seeds: must be in [1, 1000000]"),
        (["--episodes", "0"], "--episodes: must be in [1, 4294967296]"),
        (["--episodes", "x"], "expected an integer, got 'x'"),
    ],
)
def test_reproduce_with_bad_numbers_is_one_line(tmp_path, args, needle):
    code, _, err = cli(["reproduce", "--quick", "--out", str(tmp_path / "out"), *args])
    assert code == 2 and one_clean_line(err) and needle in err, err


@pytest.mark.parametrize("setting", ["hydra.launcher.n_workers=0", "hydra.launcher.max_rows=-1"])
def test_a_packed_multirun_with_bad_launcher_settings_is_one_line(tmp_path, setting):
    code, _, err = cli(
        [
            "train",
            "-m",
            "seed=0,1",
            *RUN,
            "hydra/launcher=packed",
            f"hydra.sweep.dir={tmp_path / 's'}",
            setting,
        ]
    )
    assert code == 2 and one_clean_line(err) and setting.split("=")[0] in err, err


# --------------------------------------------------------------------------- refused commands
def test_a_refused_command_writes_nothing_into_the_run(tmp_path, trained):
    """Bug (fixed): a refused command rewrote the run's ``.hydra/overrides.yaml`` and ``config.yaml``."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    before = _snapshot(run)
    for argv in (
        ["train", *RUN, "algorithm.lr_actor=0.5", f"run_dir={run}"],  # exists: neither resume nor overwrite
        ["train", *RUN, "algorithm.lr_actor=0.5", f"run_dir={run}", "resume=true"],  # another configuration
        ["train", *RUN, "seed=7", f"run_dir={run}", "resume=true"],
    ):
        code, _, err = cli(argv)
        assert code == 2 and one_clean_line(err), err
        assert _snapshot(run) == before, argv


def test_results_of_an_unknown_configuration_are_never_replaced(tmp_path, trained):
    """Bug (fixed): eval.csv without checkpoint.pt and config.yaml, then ``resume=true`` with another
    config, said "starting fresh" and cut the old 101-row eval.csv to 5 rows."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy2(trained / "eval.csv", run / "eval.csv")
    before = _snapshot(run)
    code, _, err = cli(["train", *RUN, "algorithm.lr_actor=0.5", f"run_dir={run}", "resume=true"])
    assert code == 2 and one_clean_line(err) and "no config.yaml" in err and "overwrite=true" in err, err
    assert _snapshot(run) == before
    code, _, err = cli(["train", *RUN, "algorithm.lr_actor=0.5", f"run_dir={run}", "overwrite=true"])
    assert code == 0, err


def test_resume_cuts_the_logger_files_back_and_overwrite_clears_them(tmp_path):
    """Bug (fixed): the CSV logger's files got the episodes after the checkpoint twice after every
    resume, and ``overwrite=true`` left the old run's files beside the new run's."""
    from pimbot_rl.config.compose import compose_config
    from pimbot_rl.trainers import Callback, Trainer

    run = tmp_path / "run"

    class Crash(BaseException):
        pass

    class At(Callback):
        def on_iteration_end(self, trainer, losses):
            if trainer.episode == 17:
                raise Crash

    with pytest.raises(Crash):
        Trainer(compose_config([*RUN, f"run_dir={run}"]), callbacks=[At()]).train()
    code, _, err = cli(["train", *RUN, f"run_dir={run}", "resume=true"])
    assert code == 0, err
    scalars = sorted(run.glob("logs/**/success_rate.csv"))
    assert len(scalars) == 1
    steps = [int(line.split(",")[0]) for line in scalars[0].read_text().splitlines()]
    assert steps == [5, 10, 15, 20]  # 15 once, though it was logged before the kill too
    code, _, err = cli(["train", *RUN, "seed=3", f"run_dir={run}", "overwrite=true"])
    assert code == 0, err
    logged = sorted(p.relative_to(run) for p in run.glob("logs/**/success_rate.csv"))
    assert len(logged) == 1  # the new run's only
    assert [int(line.split(",")[0]) for line in (run / logged[0]).read_text().splitlines()] == [5, 10, 15, 20]


def test_a_run_trained_with_more_threads_than_here_still_evaluates(tmp_path, trained):
    """``threads`` is checked against this machine's cores where a run trains; evaluating a run
    trained elsewhere with more threads must not trip over it."""
    import yaml

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    cfg["threads"] = limits.usable_cores() + 3
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    code, out, err = cli(["evaluate", str(run)])
    assert code == 0 and "success" in out, err
