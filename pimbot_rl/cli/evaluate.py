"""``pimbot-rl evaluate``: a trained run's checkpoint, evaluated again, optionally in another env.

Every error is one line: a bad argument or override (an unknown preset, an invalid field) exits
2, a run directory that cannot be evaluated (no or a damaged ``config.yaml`` or checkpoint, a
checkpoint of another model) and an output that cannot be written exit 1.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pimbot_rl.utils import fail, one_line_errors


def _saved_config(run_dir: Path) -> dict[str, Any]:
    """``run_dir/config.yaml`` as a dict, or a one-line error naming what is wrong with it."""
    import yaml

    path = run_dir / "config.yaml"
    if not run_dir.is_dir():
        fail(f"evaluate: {run_dir} is not a directory", 1)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        fail(f"evaluate: {path} is missing: {run_dir} is not a run directory", 1)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        fail(f"evaluate: {path} is damaged ({reason})", 1)
    if not isinstance(data, dict):
        fail(f"evaluate: {path} is damaged (it holds a {type(data).__name__}, not a run's config)", 1)
    return data


def _check_agree(run_dir: Path, saved: dict[str, Any], state: dict[str, Any]) -> None:
    """Refuse a ``config.yaml`` that disagrees with the checkpoint it sits beside (one of them is damaged)."""
    from pimbot_rl.config.schema import RUN_ONLY_FIELDS, SCHEDULE_FIELDS, config_differences

    theirs = state.get("config")
    if not isinstance(theirs, dict):
        fail(f"evaluate: {run_dir / 'checkpoint.pt'} holds no config", 1)
    diff = config_differences(saved, theirs, ignore=(*RUN_ONLY_FIELDS, *SCHEDULE_FIELDS, "n_eval"))
    if diff:
        fail(
            f"evaluate: {run_dir / 'config.yaml'} and {run_dir / 'checkpoint.pt'} disagree on "
            f"{', '.join(diff[:6])}: one of them is damaged or from another run",
            1,
        )


def cmd_evaluate(argv: Sequence[str]) -> None:
    """Evaluate a trained run's checkpoint, optionally in another env (e.g. the robot room)."""
    p = argparse.ArgumentParser(
        prog="pimbot-rl evaluate",
        description=(
            "Load RUN_DIR/checkpoint.pt and evaluate its policies (and incentive functions) with epsilon = 0. "
            "Overrides (key=value, Hydra syntax on the run's config) change e.g. env=bullet_er_2_1 for transfer."
        ),
    )
    one_line_errors(p, "evaluate")
    p.add_argument("run_dir")
    p.add_argument(
        "overrides",
        nargs="*",
        default=[],
        help="e.g. env=bullet_er_2_1 env.options.layout=triangle n_eval=20",
    )
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--json", default=None, help="write the per-seed metrics to this file")
    args = p.parse_args(list(argv))
    run_dir = Path(args.run_dir)
    cfg_dict = _saved_config(run_dir)
    env_overrides = [o for o in args.overrides if o.startswith(("env=", "env.", "+env."))]
    n_eval = None
    for o in args.overrides:
        if o in env_overrides:
            continue
        k, _, v = o.partition("=")
        if k != "n_eval" or not v.isdigit() or not 1 <= int(v) <= 10**6:
            fail(f"evaluate accepts env=..., env.<field>=... and n_eval=<int in [1, 1000000]>, got {o!r}")
        n_eval = int(v)
    if args.json is not None:  # before any work: a result that cannot be written is not computed
        out = Path(args.json)
        if not out.parent.is_dir():
            fail(f"evaluate: --json {out}: the directory {out.parent} does not exist", 1)

    from pimbot_rl.config.schema import ConfigError
    from pimbot_rl.envs.games import game_of
    from pimbot_rl.trainers import TrainConfig, Trainer
    from pimbot_rl.trainers.io import CheckpointError, load_checkpoint

    ckpt_path = Path(args.checkpoint) if args.checkpoint else run_dir / "checkpoint.pt"
    try:
        state = load_checkpoint(ckpt_path)
    except CheckpointError as err:
        fail(f"evaluate: {err}", 1)
    try:
        trained = TrainConfig.from_dict(cfg_dict).validate()
    except (ConfigError, TypeError, ValueError) as err:
        fail(f"evaluate: {run_dir / 'config.yaml'} is damaged ({err})", 1)
    if args.checkpoint is None:  # the run's own checkpoint: its config.yaml must say what it holds
        _check_agree(run_dir, cfg_dict, state)
    if env_overrides:
        from pimbot_rl.config.compose import compose_config
        from pimbot_rl.utils import one_line

        if not any(o.startswith("env=") for o in env_overrides):
            env_overrides.insert(0, f"env={trained.env.name}")
        try:
            other = compose_config([*env_overrides, "run_dir=/tmp/unused"])
        except ConfigError as err:
            fail(f"evaluate: {err}")
        except Exception as err:  # Hydra's: an unknown preset or a malformed override
            fail(f"evaluate: {one_line(err)}")
        if (other.env.n_agents, game_of(other.env.kind)) != (trained.env.n_agents, game_of(trained.env.kind)):
            fail(
                "evaluate: env: the target env must have the same agents and game as the trained one "
                f"({trained.env.name})"
            )
        cfg_dict["env"] = other.to_dict()["env"]
    if n_eval is not None:
        cfg_dict["n_eval"] = n_eval
    # run-only fields of this evaluation: one torch thread wherever the run was trained (a run of
    # threads=8 evaluates on a 2-core laptop), nothing written beside the run
    cfg_dict.update(
        run_dir=str(run_dir / "evaluate"), overwrite=True, resume=False, progress=False, threads=1
    )
    try:
        cfg = TrainConfig.from_dict(cfg_dict).validate()
        trainer = Trainer(cfg)
    except (ConfigError, ValueError) as err:
        fail(f"evaluate: {err}")
    try:  # the checks of a resume, for what evaluation needs (same game, agents, networks, seeds)
        source = trainer.load_weights(state, source=str(ckpt_path))
    except CheckpointError as err:
        fail(f"evaluate: {err}", 1)
    metrics = {k: v.tolist() for k, v in trainer.evaluate().items()}
    print(
        f"{cfg.env.name}: success {sum(metrics['success_rate']) / len(metrics['success_rate']):.2f}, "
        f"collective return {sum(metrics['collective_return']) / len(metrics['collective_return']):.2f} "
        f"(mean over {len(trainer.seeds)} seeds x {cfg.n_eval} episodes; trained {trainer.episode} episodes on "
        f"{source.env.name})"
    )
    if args.json:
        from pimbot_rl.runfiles import atomic_write_text

        try:
            atomic_write_text(args.json, json.dumps({"env": cfg.env.name, "metrics": metrics}, indent=2))
        except OSError as err:
            fail(f"evaluate: cannot write --json {args.json} ({err.strerror or err})", 1)
