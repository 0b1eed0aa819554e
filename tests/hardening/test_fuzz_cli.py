"""Fuzzing ``pimbot-rl train``'s configuration parsing: every invalid command line — unknown keys,
wrong types, out-of-range values, unknown presets, malformed override syntax, bad flags — is
one clean line on stderr (``pimbot-rl: error: ...``), a non-zero exit code, no traceback, and no
training.

Runs the CLI in-process (:func:`pimbot_rl.cli.main`, catching ``SystemExit``) for speed, plus a
few real ``python -m pimbot_rl.cli`` subprocesses.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from _hardening_common import fuzz
from hypothesis import given
from hypothesis import strategies as st

from pimbot_rl import cli

REPO = Path(__file__).resolve().parents[2]

TOP_FIELDS = {
    "adversary", "algorithm", "checkpoint_every", "defence", "device", "env", "episodes",
    "episodes_per_iter", "eval_every", "eval_video", "logger", "manipulation", "n_eval", "n_seeds",
    "overwrite", "progress", "resume", "run_dir", "seed", "seeds", "threads", "hydra",
}  # fmt: skip
INT_FIELDS = ["episodes", "episodes_per_iter", "eval_every", "n_eval", "checkpoint_every", "n_seeds", "threads",
              "seed", "env.max_steps", "env.n_agents", "env.min_at_lever", "algorithm.epsilon_div"]  # fmt: skip
FLOAT_FIELDS = ["algorithm.gamma", "algorithm.lr_actor", "algorithm.lr_incentive", "algorithm.lr_cost",
                "algorithm.r_max", "algorithm.entropy_coeff", "algorithm.cost_coeff",
                "algorithm.epsilon_start", "algorithm.epsilon_end"]  # fmt: skip
BOOL_FIELDS = ["resume", "overwrite", "progress", "eval_video", "env.randomize"]
OUT_OF_RANGE = [
    ("episodes", ["0", "-1", "-100"]),
    ("eval_every", ["0", "-5"]),
    ("n_eval", ["0"]),
    ("n_seeds", ["0", "-2"]),
    ("threads", ["0"]),
    ("checkpoint_every", ["0", "-1"]),
    ("episodes_per_iter", ["0"]),
    ("adversary", ["5", "-1", "100"]),
    ("env.min_at_lever", ["0", "10"]),
    ("env.n_agents", ["1", "0"]),
    ("env.max_steps", ["0"]),
    ("algorithm.gamma", ["1.5", "-0.1", "nan", "inf"]),
    ("algorithm.epsilon_start", ["2.0", "-1"]),
    ("algorithm.lr_actor", ["-1e-3", "-inf", "nan"]),
    ("algorithm.r_max", ["0", "-2", "inf"]),
    ("algorithm.policy_hidden", ["[]", "[0]", "[64,-3]"]),
    ("seeds", ["[]", "[1,1]"]),
    ("logger", ["[tensorboard]", "[csv,foo]"]),
    ("device", ["foo", "cuda:99", "''"]),
    ("run_dir", ["''"]),
]
#: overrides that are valid on their own and in any combination (mixed into the invalid ones)
VALID = ["env=er_4_2", "env=er_3_2", "algorithm=pg", "manipulation=fake_incentive", "defence=sanity_bound",
         "n_seeds=2", "seed=3", "adversary=1", "algorithm.lr_actor=0.001", "logger=[csv]"]  # fmt: skip
#: keys the test sets itself so that a (wrongly) accepted command line trains for 2 episodes only
SAFE = {"episodes": "2", "eval_every": "1", "n_eval": "1", "progress": "false"}

idents = st.from_regex(r"[a-z][a-z_]{1,10}", fullmatch=True)
unknown_names = idents.filter(lambda s: s not in TOP_FIELDS)
junk = st.text(alphabet=st.characters(codec="ascii", categories=["L", "N", "P", "S"]), max_size=8)
not_int = st.sampled_from(["abc", "1.5", "true", "[1,2]", "null", "'3'", "{a:1}", "1e3"])
not_float = st.sampled_from(["abc", "true", "[1]", "null", "{a:1}", "'0.5x'"])
not_bool = st.sampled_from(["maybe", "2", "yes_please", "[true]", "null", "'true'"])
presets = st.sampled_from(["env", "algorithm", "manipulation", "defence", "hydra/launcher"])
malformed_keys = st.sampled_from(["seed", "adversary", "algorithm.gamma", "checkpoint_every", "threads"])


@st.composite
def invalid_overrides(draw) -> tuple[str, str, list[str]]:
    """``(category, target key, [invalid override(s)])``."""
    kind = draw(
        st.sampled_from(
            ["unknown", "wrong_type", "out_of_range", "preset", "malformed", "flag", "manipulation"]
        )
    )
    if kind == "unknown":
        name = draw(unknown_names)
        form = draw(st.sampled_from(["{n}=1", "+{n}=1", "++{n}=x", "algorithm.{n}=1", "+env.{n}=2",
                                     "+algorithm.{n}=0.5", "manipulation.{n}=1", "+env.options.{n}=1"]))  # fmt: skip
        return kind, name, [form.format(n=name)]
    if kind == "wrong_type":
        group = draw(st.sampled_from(["int", "float", "bool"]))
        field, value = {
            "int": (st.sampled_from(INT_FIELDS), not_int),
            "float": (st.sampled_from(FLOAT_FIELDS), not_float),
            "bool": (st.sampled_from(BOOL_FIELDS), not_bool),
        }[group]
        f = draw(field)
        return kind, f, [f"{f}={draw(value)}"]
    if kind == "out_of_range":
        f, values = draw(st.sampled_from(OUT_OF_RANGE))
        return kind, f, [f"{f}={draw(st.sampled_from(values))}"]
    if kind == "preset":
        group = draw(presets)
        return kind, group, [f"{group}={draw(unknown_names)}"]
    if kind == "manipulation":  # valid preset, invalid argument values
        return (
            kind,
            "manipulation",
            draw(
                st.sampled_from(
                    [
                        ["manipulation=bypass_policy", "manipulation.action=7"],
                        ["manipulation=bypass_policy", "manipulation.action=-1"],
                        ["manipulation=fake_incentive", "manipulation.value=abc"],
                        ["manipulation=fake_incentive", "manipulation.value=nan"],
                        ["manipulation=scaled_incentive", "manipulation.up=inf"],
                        ["manipulation=scaled_incentive", "manipulation.serving_actions=[5]"],
                        ["manipulation=random_incentive", "manipulation.low=3.0"],
                        ["manipulation=toggle_bypass", "manipulation.period=0"],
                        ["env=ipd", "manipulation=bypass_policy"],
                        ["defence=sanity_bound", "defence.mode=drop"],
                        ["defence=sanity_bound", "defence.receivers=[9]"],
                        ["defence=contrast_trust", "defence.rate=0"],
                        ["manipulation=none", "+manipulation.value=3"],
                    ]
                )
            ),
        )
    if kind == "flag":
        return kind, "flag", [draw(st.sampled_from(["--foo", "--bogus-flag", "-z", "--config-name"]))]
    key = draw(malformed_keys)
    form = draw(st.sampled_from(["bare", "eq", "bracket", "brace", "interp", "sweep", "quote", "tilde"]))
    text = draw(junk)
    clean = "".join(c for c in text if c not in "[]{}()'\"\\,$=~") or "x"
    override = {
        "bare": key,
        "eq": f"={clean}",
        "bracket": f"{key}=[{clean}",
        "brace": f"{key}={{{clean}",
        "interp": f"{key}=${{zz{clean.lower()}_missing}}",
        "sweep": f"{key}=1,2",
        "quote": f"{key}='{clean}",
        "tilde": f"~zz{clean}",
    }[form]
    return kind, key, [override]


def _run_in_process(argv: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    out = capsys.readouterr()
    code = info.value.code
    return (code if isinstance(code, int) else 1), out.out, out.err


def _assert_clean_error(code: int, err: str, argv) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code != 0, argv
    assert "Traceback" not in err and 'File "' not in err, (argv, err)
    assert len(lines) == 1, (argv, err)
    assert lines[0].startswith("pimbot-rl: error: "), (argv, err)
    assert "HYDRA_FULL_ERROR" not in err, (argv, err)


@fuzz(max_examples=30)
@given(
    case=invalid_overrides(), mix=st.lists(st.sampled_from(VALID), max_size=3, unique=True), data=st.data()
)
def test_invalid_command_lines_are_one_clean_line(tmp_path_factory, capsys, case, mix, data):
    kind, target, bad = case
    run_dir = tmp_path_factory.mktemp("cli") / "run"
    safe = [f"{k}={v}" for k, v in SAFE.items() if k != target]
    bad_keys = {b.split("=")[0].lstrip("+~") for b in bad}
    mix = [m for m in mix if m.split("=")[0] not in bad_keys]  # a later valid value would win
    position = data.draw(st.integers(0, len(mix)))
    argv = ["train", *mix[:position], *bad, *mix[position:], *safe]
    if target != "run_dir":
        argv.append(f"run_dir={run_dir}")
    cwd = os.getcwd()
    os.chdir(run_dir.parent)  # (with run_dir='' Hydra writes its .hydra/ into the cwd)
    try:
        code, out, err = _run_in_process(argv, capsys)
    finally:
        os.chdir(cwd)
    _assert_clean_error(code, err, argv)
    assert code == 2, (argv, code, err)
    assert not (run_dir / "eval.csv").exists() and not (run_dir / "checkpoint.pt").exists(), argv


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["train", "foo=1"], "foo"),
        (["train", "algorithm.lr_actr=1"], "lr_actr"),
        (["train", "+foo=1"], "unknown config field(s) foo; accepted: adversary"),
        (["train", "env=nope"], "Could not find 'env/nope'; Available options in 'env': "),
        (["train", "episodes=abc"], "episodes: expected an integer, got 'abc'"),
        (["train", "adversary=7"], "adversary: must be an agent index in [0, 2)"),
        (["train", "episodes=[1"], "no viable alternative"),
        (["train", "--foo"], "unrecognized arguments: --foo"),
        (["train", "device=foo"], "device: not a torch device: 'foo'"),
        (["train", "+env.options.speed=1"], "unexpected keyword argument 'speed'"),
        (
            ["train", "manipulation=bypass_policy", "manipulation.action=7"],
            "manipulation.action: must be an action in [0, 3)",
        ),
        (["train", "episodes=${nope}"], "Interpolation key 'nope' not found (full_key: episodes)"),
        (["nonsense"], "unknown command 'nonsense'"),
    ],
)
def test_messages_name_the_problem(tmp_path, capsys, argv, needle):
    given_keys = {a.split("=")[0] for a in argv}
    argv = [
        *argv,
        *(f"{k}={v}" for k, v in SAFE.items() if k not in given_keys),
        f"run_dir={tmp_path / 'run'}",
    ]
    if argv[0] != "train":
        argv = argv[:1]
    code, _, err = _run_in_process(argv, capsys)
    _assert_clean_error(code, err, argv)
    assert needle in err, err


def test_one_line_collapses_hydra_messages():
    msg = (
        "In 'config': Could not find 'env/nope'\n\nAvailable options in 'env':\n\ter_2_1\n\tipd\n"
        "Config search path:\n\tprovider=hydra, path=pkg://hydra.conf\n"
    )
    assert (
        cli.one_line(msg) == "In 'config': Could not find 'env/nope'; Available options in 'env': er_2_1, ipd"
    )
    assert cli.one_line("Key 'x' is not in struct\n    full_key: a.x\n    object_type=dict") == (
        "Key 'x' is not in struct (full_key: a.x)"
    )
    assert "\n" not in cli.one_line("a\nb\n\nc")


@pytest.mark.slow
def test_real_subprocesses_give_one_clean_line(tmp_path):
    cases = [  # Hydra-level errors never import torch (fast); the last one is our validation
        ["train", "foo=1"],
        ["train", "env=nope"],
        ["train", "episodes=[1"],
        ["train", "--foo"],
        ["train", "episodes=${nope}"],
        ["train", "adversary=9"],
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("HYDRA_FULL_ERROR", None)
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "pimbot_rl.cli", *c, f"run_dir={tmp_path / str(i)}"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=tmp_path,
        )
        for i, c in enumerate(cases)
    ]
    for c, p in zip(cases, procs):
        out, err = p.communicate(timeout=180)
        _assert_clean_error(p.returncode, err, c)
        assert p.returncode == 2, (c, err)
        assert not out.strip(), (c, out)
