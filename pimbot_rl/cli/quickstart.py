"""``pimbot-rl quickstart`` (a short LIO training on ER(2,1)) and ``pimbot-rl demo`` (random rollouts)."""

from __future__ import annotations

from collections.abc import Sequence

from pimbot_rl.config.compose import compose_config
from pimbot_rl.utils import fail, one_line


def cmd_quickstart(argv: Sequence[str]) -> None:
    """A short real LIO training on ER(2,1), then its convergence summary."""
    from pimbot_rl.experiments.task import print_summary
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
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        cfg = compose_config(overrides)
    except (ValueError, HydraException, OmegaConfBaseException) as err:  # a bad override: usage error
        fail(one_line(err))
    print(
        f"pimbot-rl quickstart: LIO on ER(2,1), {cfg.n_seeds} seeds x {cfg.episodes} episodes "
        f"-> {cfg.run_dir}"
    )
    result = Trainer(cfg).train()
    print_summary(result, cfg)
    from pimbot_rl.experiments.convergence import summarize_run

    print(summarize_run(cfg.run_dir))


def cmd_demo(argv: Sequence[str]) -> None:
    """Build each env, run a batched random rollout and print per-agent returns."""
    from pimbot_rl.experiments.demo import random_policy_returns

    if len(argv) > 1 or (argv and not argv[0].isdigit()) or (argv and int(argv[0]) < 1):
        fail(
            f"usage: pimbot-rl demo [BATCH] (BATCH: a number of parallel episodes >= 1), got {' '.join(argv)!r}"
        )
    batch = int(argv[0]) if argv else 256
    for env, returns in random_policy_returns(batch):
        print(
            f"{env!r}: mean per-agent return of a uniformly random policy = "
            + ", ".join(f"{r:.2f}" for r in returns)
        )
