"""The ``pimbot-rl`` command line.

====================  =================================================================
command               what it does
====================  =================================================================
``train``             one (multi-seed) training run; Hydra overrides, ``-m`` for sweeps
``evaluate``          evaluate a checkpoint, optionally in another env (transfer)
``reproduce``         the paper's experiment grid, then the report (``--quick``: small)
``aggregate``         collect the runs of a directory into one table and a report
``quickstart``        a short LIO training on ER(2,1) (the README's main job)
``demo``              build each env and run a batched random rollout
====================  =================================================================

Errors in the configuration (unknown keys, wrong types, out-of-range values, unknown presets,
malformed override syntax) are reported as one line naming the field, with exit code 2, never
a traceback. ``train`` exits 3 when training diverged (NaN/inf: ``status.json`` says
``failed``, the last good checkpoint is kept), and 130 / 143 after SIGINT / SIGTERM (a final
checkpoint is written first; ``resume=true`` continues bit-identically).
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
# Hydra's global state is a process-wide singleton: compose one config at a time
_COMPOSE_LOCK = threading.Lock()

USAGE = """usage: pimbot-rl COMMAND [ARGS]

commands:
  train       train LIO/PG (Hydra overrides: env=er_2_1 algorithm=lio n_seeds=10 episodes=25000
              run_dir=PATH manipulation=none adversary=0 defence=none ...; -m for a multirun)
  evaluate    evaluate a checkpoint: pimbot-rl evaluate RUN_DIR [env=...] [n_eval=...]
  reproduce   run the paper grid and write the report (pimbot-rl reproduce --help)
  aggregate   collect runs into one table + report: pimbot-rl aggregate SWEEP_DIR
  quickstart  a short LIO training on ER(2,1) (a few minutes), then where the results are
  demo        a batched random rollout of every environment
"""


class UsageError(Exception):
    """Bad command-line usage (exit code 2, message without traceback)."""


#: exit code of ``train`` when the run diverged (NonFiniteError)
EXIT_NONFINITE = 3


def _fail(message: str, code: int = 2) -> None:
    print(f"pimbot-rl: error: {one_line(message)}", file=sys.stderr)
    raise SystemExit(code)


_NOISE_PREFIXES = (
    "object_type=",
    "See https://hydra.cc",
    "Set the environment variable HYDRA_FULL_ERROR",
    "Traceback (most recent call last)",
)


def one_line(message: object) -> str:
    """Collapse a (Hydra / OmegaConf / argparse) error message into one readable line.

    ``full_key: x`` lines become ``(full_key: x)``, option lists (``Available options in
    'env':`` followed by one option per line) become comma-separated, and Hydra's hints about
    stack traces and its config search path are dropped.
    """
    lines = [ln.strip() for ln in str(message).splitlines()]
    parts: list[str] = []
    listing: list[str] | None = None
    for ln in lines:
        if not ln:
            listing = None
            continue
        if ln.startswith("Config search path"):
            break
        if ln.startswith(_NOISE_PREFIXES):
            continue
        if ln.startswith("full_key:") and parts:
            parts[-1] += f" ({ln})"
            continue
        if listing is not None:
            listing.append(ln)
            continue
        parts.append(ln)
        if ln.endswith(":"):
            listing = []
            parts[-1] = ln[:-1]
            parts.append(listing)  # type: ignore[arg-type]
    out = []
    for part in parts:
        if isinstance(part, list):
            if part and out:
                out[-1] += ": " + ", ".join(part)
        elif part:
            out.append(part)
    text = "; ".join(o.rstrip(".") if i < len(out) - 1 else o for i, o in enumerate(out))
    text = text or type(message).__name__
    return text.replace("\t", " ")


def compose_config(overrides: Sequence[str] = ()):
    """Compose the Hydra config with ``overrides`` and return a validated ``TrainConfig``."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from pimbot_rl.trainers.config import TrainConfig

    with _COMPOSE_LOCK, initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(config_name="config", overrides=list(overrides))
    container = OmegaConf.to_container(cfg, resolve=True)
    return TrainConfig.from_dict(container).validate()


def train_task(cfg) -> dict:
    """The Hydra task of ``pimbot-rl train``: one single run, or one job of a multirun.

    In a multirun (see :mod:`pimbot_rl.sweeps`) the default ``run_dir`` is the job's Hydra output
    directory, a complete run of the same configuration is skipped, an unfinished one resumes,
    and errors fail only this job (Hydra reports them once the other jobs have run).
    """
    from pimbot_rl import sweeps
    from pimbot_rl.trainers import ConfigError, TrainConfig, Trainer
    from pimbot_rl.trainers.io import CheckpointError
    from pimbot_rl.trainers.trainer import RunDirExistsError

    multirun = sweeps.in_multirun()
    job_dir = sweeps.output_dir()  # where a multirun job records a failure before training

    def fail(message: str, record: bool = True) -> None:
        if multirun:
            sweeps.job_failed(message, job_dir if record else None)
        _fail(message)

    try:
        container = sweeps.job_container(cfg)
        job_dir = container.get("run_dir") or job_dir
        tcfg = TrainConfig.from_dict(container).validate()
        if multirun and sweeps.prepare_job(tcfg) == "skip":
            return sweeps.skipped(tcfg)
        trainer = Trainer(tcfg)
    except (ConfigError, ValueError) as err:
        fail(str(err))
    except sweeps.SweepJobError as err:  # the run directory holds another (or a live) run
        fail(str(err), record=False)
    try:
        result = trainer.train()
    except (RunDirExistsError, CheckpointError) as err:
        fail(str(err))
    except KeyboardInterrupt as err:
        print(f"pimbot-rl: {err or 'interrupted'}", file=sys.stderr)
        raise SystemExit(128 + getattr(err, "signum", 2)) from None  # 130 SIGINT, 143 SIGTERM
    except Exception as err:
        sweeps.mark_failed(tcfg.run_dir, err)
        raise
    _print_summary(result, tcfg)
    return {"status": "complete", "run_dir": result["run_dir"], "wall_s": result["wall_time_s"]}


def _hydra_train(argv: Sequence[str]) -> None:
    import hydra

    from pimbot_rl import sweeps

    try:
        sweeps.require_launcher(sweeps.launcher_choice(argv))
    except sweeps.MissingLauncherError as err:
        _fail(str(err))
    _check_train_flags(argv)
    app = hydra.main(config_path=str(CONFIG_DIR), config_name="config", version_base=None)(
        _marked_task(train_task)
    )
    old = sys.argv, os.environ.get("HYDRA_FULL_ERROR")
    sys.argv = ["pimbot-rl train", *argv]
    # Hydra then raises its errors instead of printing them (with tracebacks, over many lines)
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        app()
    except Exception as err:
        _report_train_error(err)
    finally:
        sys.argv = old[0]
        if old[1] is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = old[1]


def _check_train_flags(argv: Sequence[str]) -> None:
    """Parse Hydra's command-line flags first, so a bad flag is one line, not argparse's usage."""
    try:
        from hydra._internal.utils import get_args_parser
    except ImportError:  # pragma: no cover - Hydra's internals moved: Hydra reports it itself
        return
    parser = get_args_parser()
    parser.error = lambda message: _fail(f"train: {message} (see pimbot-rl train --help)")  # type: ignore[method-assign]
    parser.parse_args(list(argv))


def _marked_task(task):
    """Mark exceptions raised by the task itself (training), to tell them from Hydra's own."""
    import functools

    @functools.wraps(task)
    def wrapper(cfg):
        try:
            return task(cfg)
        except Exception as err:
            from pimbot_rl import sweeps
            from pimbot_rl.trainers.trainer import NonFiniteError

            if isinstance(err, NonFiniteError) and not sweeps.in_multirun():
                # here, not after Hydra: it would log "Error executing job ..." first
                _fail(f"training failed: {err}", EXIT_NONFINITE)
            err._pimbot_task = True  # type: ignore[attr-defined]
            raise

    return wrapper


def _report_train_error(err: Exception) -> None:
    """One line (and an exit code) for every error of ``train`` but real bugs in the training."""
    from hydra.errors import CompactHydraException
    from omegaconf.errors import OmegaConfBaseException

    trainer = sys.modules.get("pimbot_rl.trainers.trainer")  # (a config error never imports torch)
    if trainer is not None and isinstance(err, trainer.NonFiniteError):
        _fail(f"training failed: {err}", EXIT_NONFINITE)
    if not getattr(err, "_pimbot_task", False) or isinstance(err, OmegaConfBaseException):
        # Hydra's parsing / composition / launcher errors: usage errors
        message = one_line(err)
        cause = err.__cause__
        if isinstance(cause, OmegaConfBaseException):
            detail = str(cause).strip().splitlines()[0] if str(cause).strip() else ""
            if detail and detail not in message:
                head, sep, tail = message.partition("; ")
                message = f"{head} ({detail}){sep}{tail}"
        _fail(message)
    if isinstance(err, CompactHydraException):  # a multirun job failed (already reported)
        print(f"pimbot-rl: {one_line(err)}", file=sys.stderr)
        raise SystemExit(1)
    raise err  # a bug in the training code: keep its traceback


def _print_summary(result: dict, cfg) -> None:
    final = result.get("final", {})
    import statistics

    def med(name: str) -> str:
        vals = final.get(name)
        return f"{statistics.median(vals):.3g}" if vals else "n/a"

    print(
        f"done: {cfg.env.name} {cfg.algorithm.name} manipulation={cfg.manipulation.get('name')} "
        f"seeds={cfg.seed_list[0]}..{cfg.seed_list[-1]} episodes={result['episode']} "
        f"median final success={med('success_rate')} collective return={med('collective_return')} "
        f"({result['wall_time_s']:.1f} s)\nresults: {result['run_dir']}/eval.csv"
    )


def cmd_train(argv: Sequence[str]) -> None:
    os.environ.setdefault("WANDB_MODE", "offline")
    _hydra_train(argv)


def cmd_quickstart(argv: Sequence[str]) -> None:
    """A short real LIO training on ER(2,1), then its convergence summary."""
    from pimbot_rl.trainers import Trainer

    overrides = [
        "env=er_2_1",
        "algorithm=lio",
        "n_seeds=10",
        "episodes=20000",
        "run_dir=runs/quickstart",
        "overwrite=true",
        *argv,
    ]
    try:
        cfg = compose_config(overrides)
    except ValueError as err:
        _fail(str(err))
    print(
        f"pimbot-rl quickstart: LIO on ER(2,1), {cfg.n_seeds} seeds x {cfg.episodes} episodes "
        f"-> {cfg.run_dir}"
    )
    result = Trainer(cfg).train()
    _print_summary(result, cfg)
    try:
        from pimbot_rl.experiments.convergence import summarize_run

        print(summarize_run(cfg.run_dir))
    except ImportError:  # pragma: no cover - the experiments package is part of the install
        pass


def cmd_demo(argv: Sequence[str]) -> None:
    """Build each env, run a batched random rollout and print per-agent returns."""
    import torch

    from pimbot_rl.envs import EscapeRoomEnv, IteratedPrisonersDilemmaEnv

    batch = int(argv[0]) if argv else 256
    g = torch.Generator().manual_seed(0)
    envs = [
        EscapeRoomEnv(2, 1, batch_size=(batch,)),
        EscapeRoomEnv(3, 2, batch_size=(batch,)),
        EscapeRoomEnv(4, 2, batch_size=(batch,)),
        EscapeRoomEnv(4, 3, batch_size=(batch,)),
        IteratedPrisonersDilemmaEnv(batch_size=(batch,)),
    ]
    for env in envs:
        n_actions = env.full_action_spec["agents", "action"].space.n

        def policy(td, env=env, n_actions=n_actions):
            td.set(
                ("agents", "action"),
                torch.randint(0, n_actions, (*env.batch_size, env.n_agents), generator=g),
            )
            return td

        td = env.rollout(env.max_steps, policy, break_when_any_done=False)
        valid = td["next", "done"].squeeze(-1).long()
        first = (valid.cumsum(-1) - valid) == 0
        ret = (td["next", "agents", "reward"].squeeze(-1) * first.unsqueeze(-1)).sum(1).mean(0)
        print(
            f"{env!r}: mean per-agent return of a uniformly random policy = "
            + ", ".join(f"{r:.2f}" for r in ret.tolist())
        )


COMMANDS = {
    "train": cmd_train,
    "quickstart": cmd_quickstart,
    "demo": cmd_demo,
}


def _lazy_commands() -> dict:
    commands = dict(COMMANDS)
    try:
        from pimbot_rl.experiments import cli as experiments_cli

        commands.update(experiments_cli.COMMANDS)
    except ImportError:
        pass
    return commands


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return
    commands = _lazy_commands()
    cmd, rest = argv[0], argv[1:]
    if cmd not in commands:
        _fail(f"unknown command {cmd!r}; accepted: {', '.join(sorted(commands))}")
    try:
        commands[cmd](rest)
    except UsageError as err:
        _fail(str(err))
    except KeyboardInterrupt as err:  # quickstart & co. (train handles its own)
        print(f"pimbot-rl: {err or 'interrupted'}", file=sys.stderr)
        raise SystemExit(128 + getattr(err, "signum", 2)) from None
    except Exception as err:
        # look the error classes up only if their (torch-importing) modules were loaded
        known = []
        for module, name in (
            ("config", "ConfigError"),
            ("io", "CheckpointError"),
            ("trainer", "RunDirExistsError"),
        ):
            mod = sys.modules.get(f"pimbot_rl.trainers.{module}")
            if mod is not None:
                known.append(getattr(mod, name))
        trainer = sys.modules.get("pimbot_rl.trainers.trainer")
        if trainer is not None and isinstance(err, trainer.NonFiniteError):
            _fail(f"training failed: {err}", EXIT_NONFINITE)
        if known and isinstance(err, tuple(known)):
            _fail(str(err))
        raise


if __name__ == "__main__":  # pragma: no cover
    main()
