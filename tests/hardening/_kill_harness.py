"""Kill a real ``pimbot-rl train`` process at random moments, resume it, compare with a clean run.

Run as a script (``python _kill_harness.py SPEC_JSON``); prints one JSON summary line.

Starting a Python interpreter with torch, TorchRL and Hydra costs seconds, so the harness imports
them once and ``fork()``s one child per attempt: each child is a real OS process running the
``pimbot-rl train`` entry point (:func:`pimbot_rl.cli.main`) exactly as the console script does,
and is killed with a real signal. The parent never runs torch code before forking (so no
intra-op thread pool is inherited), and children leave through ``os._exit``.

Per scenario:

1. an uninterrupted reference run;
2. per chain, on its own run_dir: start (``resume=true`` every time, which starts fresh when
   there is no checkpoint yet), wait until training has started (``status.json`` of the child's
   pid), sleep a seeded random fraction of the reference's training time (and, with ``during_checkpoint_write``, until a checkpoint
   temp file exists), send the signal, record what was on disk; repeat ``kills`` times, then
   let the last resume finish;
3. compare ``eval.csv`` (text) and every tensor of the final checkpoint with the reference.
"""

from __future__ import annotations

import json
import os
import random
import signal
import sys
import time
from pathlib import Path


def _child(argv: list[str]) -> None:
    code = 0
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
        from pimbot_rl import cli

        cli.main(argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    except BaseException:  # pragma: no cover - reported through the exit code
        import traceback

        traceback.print_exc()
        code = 99
    finally:
        sys.stderr.flush()
        os._exit(code)


def _spawn(argv: list[str]) -> int:
    pid = os.fork()
    if pid == 0:  # child
        _child(argv)
    return pid


def _status(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "status.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _wait_started(pid: int, run_dir: Path, timeout: float = 60.0) -> bool:
    """Until the child's training loop runs (its status says running with its pid)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done:
            return False
        st = _status(run_dir)
        if st and st.get("pid") == pid and st.get("status") == "running":
            return True
        time.sleep(0.005)
    raise TimeoutError("the training child did not start")


def _rc(status: int) -> int:
    if os.WIFSIGNALED(status):
        return -os.WTERMSIG(status)
    return os.WEXITSTATUS(status)


def _train_args(overrides: list[str], run_dir: Path, *extra: str) -> list[str]:
    return ["train", *overrides, f"run_dir={run_dir}", "progress=false", *extra]


def _checkpoint_episode(run_dir: Path) -> int | None:
    from pimbot_rl.trainers.io import CheckpointError, load_checkpoint

    try:
        return int(load_checkpoint(run_dir / "checkpoint.pt")["episode"])
    except CheckpointError:
        return None


def _wait_for_temp_file(run_dir: Path, timeout: float) -> bool:
    """Busy-poll for a ``.*.tmp`` file: an atomic write is in progress (between its temp file
    and the rename), so a signal sent now lands inside it."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        with os.scandir(run_dir) as it:
            if any(e.name.startswith(".checkpoint.pt.") and e.name.endswith(".tmp") for e in it):
                return True
    return False


def run_chain(chain_spec: dict, overrides: list[str], chain: Path, train_s: float) -> dict:
    """``delay`` is a fraction of the reference's training time ``train_s`` (machine-independent)."""
    overrides = [*overrides, *chain_spec.get("extra", [])]
    sig = getattr(signal, chain_spec.get("signal", "SIGKILL"))
    rng = random.Random(chain_spec["seed"])
    attempts = []
    for _ in range(chain_spec["kills"]):
        pid = _spawn(_train_args(overrides, chain, "resume=true"))
        started = _wait_started(pid, chain)
        delay = rng.uniform(*chain_spec["delay"]) * train_s
        aimed = False
        if started:
            time.sleep(delay)
            if chain_spec.get("during_checkpoint_write"):
                aimed = _wait_for_temp_file(chain, 2.0)
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        _, st = os.waitpid(pid, 0)
        rc = _rc(st)
        temps = sorted(p.name for p in chain.glob(".*.tmp"))
        csv_path = chain / "eval.csv"
        text = csv_path.read_text() if csv_path.exists() else ""
        attempts.append(
            {
                "delay": round(delay, 3),
                "rc": rc,
                "status": (_status(chain) or {}).get("status"),
                "checkpoint_episode": _checkpoint_episode(chain),
                "csv_rows": max(0, len(text.splitlines()) - 1),
                "torn_csv": bool(text) and not text.endswith("\n"),
                "aimed_at_write": aimed,
                "during_write": any(t.startswith(".checkpoint.pt.") for t in temps),
                "temps": temps,
            }
        )
        if rc == 0:  # finished before the signal came
            break
    finals = 0
    while True:  # resume to the end
        pid = _spawn(_train_args(overrides, chain, "resume=true"))
        _, st = os.waitpid(pid, 0)
        finals += 1
        if _rc(st) == 0 or finals > 3:
            break
    return {"name": chain_spec["name"], "attempts": attempts, "final_rc": _rc(st)}


def run_scenario(spec: dict, root: Path) -> list[dict]:
    """One uninterrupted reference, then every chain of ``spec`` compared with it.

    Chains may differ in ``checkpoint_every`` (``extra``): it changes when state is saved,
    never what is computed, so every chain must reproduce the same reference exactly.
    """
    import torch

    from pimbot_rl.trainers.io import load_checkpoint

    overrides = list(spec["overrides"])
    ref = root / f"{spec['name']}_ref"
    pid = _spawn(_train_args(overrides, ref))
    _wait_started(pid, ref)
    t0 = time.monotonic()
    _, st = os.waitpid(pid, 0)
    train_s = time.monotonic() - t0
    assert _rc(st) == 0, f"reference run failed: {_rc(st)}"
    a = load_checkpoint(ref / "checkpoint.pt")
    ref_csv = (ref / "eval.csv").read_text()
    out = []
    for chain_spec in spec["chains"]:
        chain = root / f"{spec['name']}_{chain_spec['name']}"
        res = run_chain(chain_spec, overrides, chain, train_s)
        res["reference_train_s"] = round(train_s, 3)
        b = load_checkpoint(chain / "checkpoint.pt")
        res.update(
            # the configuration every process of the chain composed (a preset edited while the
            # test runs would change it: reported as such, not as a resume bug)
            same_config=_learning_config(ref) == _learning_config(chain),
            csv_identical=ref_csv == (chain / "eval.csv").read_text(),
            csv_rows=len(ref_csv.splitlines()) - 1,
            params_identical=len(a["policy"]) == len(b["policy"])
            and all(
                torch.equal(x, y) for x, y in zip(a["policy"] + a["incentive"], b["policy"] + b["incentive"])
            ),
            optimiser_identical=_same(a["opt_incentive"], b["opt_incentive"])
            and _same(a["opt_cost"], b["opt_cost"]),
            streams_identical=a["streams"] == b["streams"] and a["eval_streams"] == b["eval_streams"],
            episode=int(b["episode"]),
            leftover_temps=sorted(p.name for p in chain.glob(".*.tmp")),
        )
        out.append(res)
    return out


def _learning_config(run_dir: Path) -> dict:
    import yaml

    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    for k in ("checkpoint_every", "run_dir", "resume", "overwrite", "progress", "logger"):
        cfg.pop(k, None)
    return cfg


def _same(x, y) -> bool:
    import torch

    if isinstance(x, torch.Tensor) or isinstance(y, torch.Tensor):
        return isinstance(x, torch.Tensor) and isinstance(y, torch.Tensor) and torch.equal(x, y)
    if isinstance(x, dict) and isinstance(y, dict):
        return x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)) and isinstance(y, (list, tuple)):
        return len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y))
    return x == y


def main() -> None:
    spec = json.loads(sys.argv[1])
    os.environ["WANDB_MODE"] = "offline"
    import torch

    import pimbot_rl.cli  # import once, before forking
    import pimbot_rl.trainers  # noqa: F401

    torch.set_num_threads(1)  # no intra-op thread pool in the parent, hence none across fork()

    root = Path(spec["root"])
    out = [r for s in spec["scenarios"] for r in run_scenario(s, root)]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
