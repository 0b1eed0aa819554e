"""The corruption matrix: damage one file of a run, then resume, evaluate or aggregate it.

A run directory in one of two states (``partial``: killed at episode 28 with its checkpoint at
20 and evaluation rows to 25; ``complete``) gets one of its files damaged (:data:`CORRUPTIONS`
× :data:`FILES`); then one command reads it (:data:`OPS`). Every outcome is judged against the
uninterrupted run:

* ``recovered``: the command succeeded and its result is exactly the undamaged one (a resume
  ends byte-identical to the reference, an evaluation prints what it prints undamaged, the
  aggregator returns the reference's rows for a complete run or a prefix of them otherwise);
* ``refused``: one line ``pimbot-rl: error: ...`` that names the damaged file (the aggregator:
  the run is listed as not complete, its detail naming the file), and nothing was lost:
  putting the file back and resuming ends byte-identical to the reference;
* ``silently wrong`` (a result that differs), ``traceback`` (anything but one clean line) or
  ``lost`` (refused, but the run cannot be finished any more): the defects counted.

Run as a script (``python _corruption.py``) it runs the whole matrix and prints the counts;
``test_corruption.py`` runs it as tests.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

RUN = [
    "env=er_2_1",
    "n_seeds=2",
    "episodes=40",
    "eval_every=5",
    "n_eval=2",
    "checkpoint_every=10",
    "progress=false",
]
FILES = ("eval.csv", "checkpoint.pt", "status.json", "config.yaml", "meta.json")
BASES = ("partial", "complete")


def _cut_half(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _cut_tail(p: Path) -> None:
    p.write_bytes(p.read_bytes()[:-10])


def _garbage(p: Path) -> None:
    with open(p, "ab") as f:
        f.write(b"garbage,\x00\xff,1\n")


def _flip(p: Path) -> None:
    data = bytearray(p.read_bytes())
    i = int(len(data) * 0.6)
    data[i] ^= 0x01  # a digit becomes another digit: a different number, not a parse error
    p.write_bytes(bytes(data))


def _directory(p: Path) -> None:
    p.unlink()
    p.mkdir()


CORRUPTIONS: dict[str, Callable[[Path], None]] = {
    "truncate_half": _cut_half,
    "truncate_tail": _cut_tail,
    "delete": Path.unlink,
    "garbage": _garbage,
    "flip": _flip,
    "empty": lambda p: p.write_bytes(b""),
    "list": lambda p: p.write_bytes(b"[1, 2]\n"),
    "directory": _directory,
}

OPS = ("resume", "evaluate", "aggregate")


#: which files each command reads (the test suite damages those; the script, every file)
READS = {
    "resume": ("eval.csv", "checkpoint.pt"),
    "evaluate": ("config.yaml", "checkpoint.pt"),
    "aggregate": ("status.json", "config.yaml", "eval.csv"),
}
#: ... and a few that the command does not read, but writes (it must still end exactly)
SPOT_CHECKS = [
    ("partial", "status.json", "delete", "resume"),
    ("partial", "status.json", "directory", "resume"),
    ("partial", "config.yaml", "list", "resume"),
    ("complete", "config.yaml", "delete", "resume"),
    ("partial", "meta.json", "garbage", "resume"),
]


def cases(full: bool = True) -> list[tuple[str, str, str, str]]:
    """``(base, file, corruption, op)`` of the matrix.

    ``full``: every file under every command (meta.json, read by no command, with two
    corruptions). Otherwise the files each command reads (:data:`READS`; ``evaluate`` on the
    complete run only) and :data:`SPOT_CHECKS`: what the test suite runs.
    """
    out = []
    for base in BASES:
        for name in FILES:
            for corruption in CORRUPTIONS:
                if name == "meta.json" and corruption not in ("delete", "garbage"):
                    continue
                for op in OPS:
                    if full or (name in READS[op] and (op != "evaluate" or base == "complete")):
                        out.append((base, name, corruption, op))
    return out if full else out + SPOT_CHECKS


# ----------------------------------------------------------------------------- the runs
def cli(argv: list[str]) -> tuple[int, str, str]:
    """``pimbot-rl ARGV`` in this process: exit code, stdout, stderr."""
    from pimbot_rl import cli as entry

    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            entry.main(argv)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
        except BaseException:  # a traceback: what the command would print
            import traceback

            traceback.print_exc()
            code = 99
    return code, out.getvalue(), err.getvalue()


def make_bases(root: Path) -> dict[str, Path]:
    """The reference (complete) run and a partial one (killed at 28, checkpoint at 20)."""
    from pimbot_rl.config.compose import compose_config
    from pimbot_rl.trainers import Callback, Trainer

    ref = root / "complete"
    code, _, err = cli(["train", *RUN, f"run_dir={ref}"])
    assert code == 0, err

    class Crash(BaseException):
        pass

    class At28(Callback):
        def on_iteration_end(self, trainer, losses):
            if trainer.episode == 28:
                raise Crash

    partial = root / "partial"
    try:
        Trainer(compose_config([*RUN, f"run_dir={partial}"]), callbacks=[At28()]).train()
    except Crash:
        pass
    status = json.loads((partial / "status.json").read_text())
    status["pid"] = 2**22 + 12345  # as a killed process leaves it: its pid is gone
    (partial / "status.json").write_text(json.dumps(status))
    return {"complete": ref, "partial": partial}


def same_run(a: Path, b: Path) -> bool:
    """Byte-identical eval.csv and an identical final checkpoint (weights, optimisers, streams)."""
    import torch

    from pimbot_rl.trainers.io import CheckpointError, load_checkpoint

    try:
        if (a / "eval.csv").read_bytes() != (b / "eval.csv").read_bytes():
            return False
        x, y = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
    except (OSError, CheckpointError):
        return False
    tx, ty = [*x["policy"], *x["incentive"]], [*y["policy"], *y["incentive"]]
    return (
        x["episode"] == y["episode"]
        and len(tx) == len(ty)
        and all(torch.equal(p, q) for p, q in zip(tx, ty))
        and x["streams"] == y["streams"]
        and x["eval_streams"] == y["eval_streams"]
    )


def one_clean_line(err: str) -> bool:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    return len(lines) == 1 and lines[0].startswith("pimbot-rl: error: ") and "Traceback" not in err


def _resume(run: Path) -> tuple[int, str, str]:
    return cli(["train", *RUN, f"run_dir={run}", "resume=true"])


def _restore(run: Path, pristine: Path, name: str) -> None:
    target = run / name
    if target.is_dir():
        shutil.rmtree(target)
    elif target.exists():
        target.unlink()
    shutil.copy2(pristine / name, target)


def judge(
    case: tuple[str, str, str, str], root: Path, bases: dict[str, Path], evaluated: dict[str, str]
) -> str:
    """Run one case in ``root``; returns its outcome (see the module docstring) and, after ``:``, why."""
    import pandas as pd

    from pimbot_rl.experiments.aggregate import read_run

    base, name, corruption, op = case
    run = root / "run"
    shutil.copytree(bases[base], run)
    CORRUPTIONS[corruption](run / name)
    reference = bases["complete"]
    if op == "aggregate":
        try:
            rec = read_run(run)
        except Exception as err:
            return f"traceback: {type(err).__name__}: {err}"
        ref_df = pd.read_csv(reference / "eval.csv")
        if rec.status == "complete":
            ok = rec.eval is not None and rec.eval.equals(ref_df)
            return "recovered" if ok else "silently wrong: complete with other rows"
        if rec.eval is not None and not rec.eval.equals(ref_df.iloc[: len(rec.eval)].reset_index(drop=True)):
            return "silently wrong: rows that are not the run's"
        if not rec.detail:
            return "silently wrong: not complete, without a reason"
        if rec.status == "unreadable" and name not in rec.detail:
            return f"refused without naming {name}: {rec.detail}"
        return "refused" if rec.status == "unreadable" else "recovered"
    if op == "evaluate":
        code, out, err = cli(["evaluate", str(run), "n_eval=2"])
        if code == 0:
            return "recovered" if out == evaluated[base] else f"silently wrong: {out!r}"
        if not one_clean_line(err):
            return f"traceback: {err[-300:]}"
        return "refused" if name in err else f"refused without naming {name}: {err.strip()}"
    code, _, err = _resume(run)
    if code == 0:
        return "recovered" if same_run(run, reference) else "silently wrong: the resumed run differs"
    if not one_clean_line(err):
        return f"traceback: {err[-300:]}"
    if name not in err:
        return f"refused without naming {name}: {err.strip()}"
    _restore(run, bases[base], name)  # nothing lost: with the file back, the run finishes
    code, _, err = _resume(run)
    if code != 0 or not same_run(run, reference):
        return f"lost: after restoring {name}, the resume gives {code} {err.strip()[:200]}"
    return "refused"


def evaluations(bases: dict[str, Path]) -> dict[str, str]:
    """What ``evaluate`` prints for each undamaged base."""
    out = {}
    for base, path in bases.items():
        code, text, err = cli(["evaluate", str(path), "n_eval=2"])
        assert code == 0, err
        out[base] = text
    return out


def main() -> None:
    import os
    import tempfile

    os.environ.setdefault("WANDB_MODE", "offline")
    root = Path(tempfile.mkdtemp(prefix="corruption_"))
    bases = make_bases(root / "bases")
    evaluated = evaluations(bases)
    counts: dict[str, int] = {}
    for i, case in enumerate(cases()):
        outcome = judge(case, root / f"case{i}", bases, evaluated)
        kind = outcome.split(":")[0]
        counts[kind] = counts.get(kind, 0) + 1
        if kind not in ("recovered", "refused"):
            print(f"{case}: {outcome}", file=sys.stderr)
    print(json.dumps({"cases": len(cases()), **counts}))


if __name__ == "__main__":
    main()
