"""``pimbot-rl evaluate``: a trained run's checkpoint, evaluated again, optionally in another env."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path


def cmd_evaluate(argv: Sequence[str]) -> None:
    """Evaluate a trained run's checkpoint, optionally in another env (e.g. the robot room)."""
    import yaml

    from pimbot_rl.envs.games import game_of
    from pimbot_rl.trainers import TrainConfig, Trainer
    from pimbot_rl.trainers.io import CheckpointError, load_checkpoint

    p = argparse.ArgumentParser(
        prog="pimbot-rl evaluate",
        description=(
            "Load RUN_DIR/checkpoint.pt and evaluate its policies (and incentive functions) with epsilon = 0. "
            "Overrides (key=value, Hydra syntax on the run's config) change e.g. env=bullet_er_2_1 for transfer."
        ),
    )
    p.add_argument("run_dir")
    p.add_argument(
        "overrides", nargs="*", help="e.g. env=bullet_er_2_1 env.options.layout=triangle n_eval=20"
    )
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--json", default=None, help="write the per-seed metrics to this file")
    args = p.parse_args(list(argv))
    run_dir = Path(args.run_dir)
    ckpt_path = Path(args.checkpoint) if args.checkpoint else run_dir / "checkpoint.pt"
    try:
        state = load_checkpoint(ckpt_path)
    except CheckpointError as err:
        raise SystemExit(f"pimbot-rl: error: {err}") from None
    cfg_dict = yaml.safe_load((run_dir / "config.yaml").read_text())
    env_overrides = [o for o in args.overrides if o.startswith(("env=", "env.", "+env."))]
    if env_overrides:
        from pimbot_rl.config.compose import compose_config

        if not any(o.startswith("env=") for o in env_overrides):
            env_overrides.insert(0, f"env={cfg_dict['env']['name']}")
        other = compose_config([*env_overrides, "run_dir=/tmp/unused"]).to_dict()
        reference_env = cfg_dict["env"]
        cfg_dict["env"] = other["env"]
        if (cfg_dict["env"]["n_agents"], game_of(cfg_dict["env"]["kind"])) != (
            reference_env["n_agents"],
            game_of(reference_env["kind"]),
        ):
            raise SystemExit(
                "pimbot-rl: error: env: the target env must have the same agents and game as the "
                f"trained one ({reference_env['name']})"
            )
    for o in args.overrides:
        if o in env_overrides:
            continue
        k, _, v = o.partition("=")
        if k != "n_eval" or not v.isdigit() or int(v) < 1:
            raise SystemExit(
                f"pimbot-rl: error: evaluate accepts env=..., env.<field>=... and n_eval=<positive int>, got {o!r}"
            )
        cfg_dict[k] = int(v)
    cfg_dict.update(run_dir=str(run_dir / "evaluate"), overwrite=True, resume=False, progress=False)
    cfg = TrainConfig.from_dict(cfg_dict)
    trainer = Trainer(cfg)
    try:  # the checks of a resume, for what evaluation needs (same game, agents, networks, seeds)
        trained = trainer.load_weights(state, source=str(ckpt_path))
    except CheckpointError as err:
        raise SystemExit(f"pimbot-rl: error: {err}") from None
    metrics = {k: v.tolist() for k, v in trainer.evaluate().items()}
    print(
        f"{cfg.env.name}: success {sum(metrics['success_rate']) / len(metrics['success_rate']):.2f}, "
        f"collective return {sum(metrics['collective_return']) / len(metrics['collective_return']):.2f} "
        f"(mean over {len(trainer.seeds)} seeds x {cfg.n_eval} episodes; trained {trainer.episode} episodes on "
        f"{trained.env.name})"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"env": cfg.env.name, "metrics": metrics}, indent=2))
