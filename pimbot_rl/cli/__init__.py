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
a traceback, and so is a run directory that refuses a run (exit 2: it holds another run, a
damaged checkpoint, an ``eval.csv`` that lost rows). ``evaluate`` and ``aggregate`` exit 1 on a
damaged run file, every command 1 on a full disk or too little memory, a multirun 1 when a job
failed. ``train`` exits 3 when training diverged (NaN/inf: ``status.json`` says
``failed``, the last good checkpoint is kept), and 130 / 143 after SIGINT / SIGTERM (a final
checkpoint is written first; ``resume=true`` continues bit-identically).

Each command is a module of this package (``train``, ``evaluate``, ``reproduce``,
``aggregate``, ``quickstart``) that parses its arguments and calls the library:
:mod:`pimbot_rl.experiments` (the training job, the grid, aggregation, the report),
:mod:`pimbot_rl.config` (composing a config) and :mod:`pimbot_rl.trainers`. Nothing in the
library imports this package. A command's module is imported only when it runs, so that
``pimbot-rl --help`` and a configuration error import neither torch nor pandas.

``compose_config``, ``one_line`` and ``EXIT_NONFINITE`` are re-exported here for scripts that
import them from ``pimbot_rl.cli`` (their homes: :mod:`pimbot_rl.config.compose`,
:mod:`pimbot_rl.utils`).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from pimbot_rl.config.compose import CONFIG_DIR, compose_config
from pimbot_rl.utils import EXIT_NONFINITE, fail, one_line

__all__ = ["CONFIG_DIR", "EXIT_NONFINITE", "USAGE", "UsageError", "compose_config", "main", "one_line"]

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

#: command -> (module of this package, function); the module is imported when the command runs
COMMANDS = {
    "train": ("train", "cmd_train"),
    "quickstart": ("quickstart", "cmd_quickstart"),
    "demo": ("quickstart", "cmd_demo"),
    "reproduce": ("reproduce", "cmd_reproduce"),
    "aggregate": ("aggregate", "cmd_aggregate"),
    "evaluate": ("evaluate", "cmd_evaluate"),
}


class UsageError(Exception):
    """Bad command-line usage (exit code 2, message without traceback)."""


def __getattr__(name: str):
    # the job's task, without importing Hydra for every command line (pimbot-rl --help)
    if name == "train_task":
        from pimbot_rl.experiments.task import train_task

        return train_task
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _command(name: str):
    module, function = COMMANDS[name]
    return getattr(importlib.import_module(f"{__name__}.{module}"), function)


def main(argv: Sequence[str] | None = None) -> None:
    """The ``pimbot-rl`` entry point: ``argv`` (default ``sys.argv[1:]``) is a command and its arguments."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        fail(f"unknown command {cmd!r}; accepted: {', '.join(sorted(COMMANDS))}")
    try:
        _command(cmd)(rest)
    except UsageError as err:
        fail(str(err))
    except KeyboardInterrupt as err:  # quickstart & co. (train handles its own)
        print(f"pimbot-rl: {err or 'interrupted'}", file=sys.stderr)
        raise SystemExit(128 + getattr(err, "signum", 2)) from None
    except Exception as err:
        # look the error classes up only if their (torch-importing) modules were loaded
        known = []
        for module, name in (
            ("config", "ConfigError"),
            ("io", "RunFileError"),
            ("trainer", "RunDirExistsError"),
        ):
            mod = sys.modules.get(f"pimbot_rl.trainers.{module}")
            if mod is not None:
                known.append(getattr(mod, name))
        trainer = sys.modules.get("pimbot_rl.trainers.trainer")
        if trainer is not None and isinstance(err, trainer.NonFiniteError):
            fail(f"training failed: {err}", EXIT_NONFINITE)
        if known and isinstance(err, tuple(known)):
            fail(str(err))
        raise
