"""``pimbot-rl train``: Hydra's command line around :func:`pimbot_rl.experiments.task.train_task`.

Hydra parses the overrides, composes the config and runs the task once (or once per job with
``-m``, through the launcher of ``hydra/launcher=...``). This module turns what can go wrong on
the way into one line and an exit code: a bad flag, override or preset is a usage error (2), a
missing launcher plugin names the extra to install (2), a diverged run exits 3, a failed job of
a multirun 1; a bug in the training keeps its traceback.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from pimbot_rl.config.compose import CONFIG_DIR
from pimbot_rl.utils import EXIT_NONFINITE, fail, one_line


def cmd_train(argv: Sequence[str]) -> None:
    """``pimbot-rl train [OVERRIDES] [-m]``: one training run, or a Hydra multirun of them."""
    os.environ.setdefault("WANDB_MODE", "offline")
    _hydra_train(argv)


def _hydra_train(argv: Sequence[str]) -> None:
    import hydra

    from pimbot_rl.experiments.launch import MissingLauncherError, launcher_choice, require_launcher
    from pimbot_rl.experiments.task import train_task

    try:
        require_launcher(launcher_choice(argv))
    except MissingLauncherError as err:
        fail(str(err))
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
    parser.error = lambda message: fail(f"train: {message} (see pimbot-rl train --help)")  # type: ignore[method-assign]
    parser.parse_args(list(argv))


def _marked_task(task):
    """Mark exceptions raised by the task itself (training), to tell them from Hydra's own."""
    import functools

    @functools.wraps(task)
    def wrapper(cfg):
        try:
            return task(cfg)
        except Exception as err:
            from pimbot_rl.experiments.task import in_multirun
            from pimbot_rl.trainers.trainer import NonFiniteError

            if isinstance(err, NonFiniteError) and not in_multirun():
                # here, not after Hydra: it would log "Error executing job ..." first
                fail(f"training failed: {err}", EXIT_NONFINITE)
            err._pimbot_task = True  # type: ignore[attr-defined]
            raise

    # Hydra names the job (hydra.job.name) after the module of the task function, unwrapped: the
    # job's log file (RUN_DIR/cli.log) and `train --help` ("cli is powered by Hydra") keep the
    # name they had when the task was defined in pimbot_rl/cli.py
    del wrapper.__wrapped__
    wrapper.__module__ = "pimbot_rl.cli"
    return wrapper


def _report_train_error(err: Exception) -> None:
    """One line (and an exit code) for every error of ``train`` but real bugs in the training."""
    from hydra.errors import CompactHydraException
    from omegaconf.errors import OmegaConfBaseException

    trainer = sys.modules.get("pimbot_rl.trainers.trainer")  # (a config error never imports torch)
    if trainer is not None and isinstance(err, trainer.NonFiniteError):
        fail(f"training failed: {err}", EXIT_NONFINITE)
    if not getattr(err, "_pimbot_task", False) or isinstance(err, OmegaConfBaseException):
        # Hydra's parsing / composition / launcher errors: usage errors
        message = one_line(err)
        cause = err.__cause__
        if isinstance(cause, OmegaConfBaseException):
            detail = str(cause).strip().splitlines()[0] if str(cause).strip() else ""
            if detail and detail not in message:
                head, sep, tail = message.partition("; ")
                message = f"{head} ({detail}){sep}{tail}"
        fail(message)
    if isinstance(err, CompactHydraException):  # a multirun job failed (already reported)
        print(f"pimbot-rl: {one_line(err)}", file=sys.stderr)
        raise SystemExit(1)
    raise err  # a bug in the training code: keep its traceback
