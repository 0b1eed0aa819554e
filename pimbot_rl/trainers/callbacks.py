"""Ready-made trainer callbacks."""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import torch
from tensordict import TensorDictBase

from pimbot_rl import keys
from pimbot_rl.trainers.trainer import Callback, Trainer
from pimbot_rl.transforms.act import ActPipeline

log = logging.getLogger("pimbot_rl")


def seed_policy(trainer: Trainer, seed_index: int = 0, generator: torch.Generator | None = None):
    """A TorchRL-style policy (td -> td) acting with one seed's policy (ε = 0) and incentives.

    It works on unbatched envs (``batch_size=()``) such as the one a video is recorded from.
    """
    gen = generator or torch.Generator().manual_seed(trainer.seeds[seed_index] & 0x7FFFFFFF)
    pol = trainer.policy
    params = [p.detach()[seed_index : seed_index + 1] for p in pol.parameter_list()]
    probs_fn = pol.prepared(params, 0.0)
    give = None
    if trainer.incentive is not None:
        inc_params = [p.detach()[seed_index : seed_index + 1] for p in trainer.incentive.parameter_list()]
        give = trainer.incentive.prepared(inc_params)

    # this seed's own copy of the manipulations (a stochastic one gets this seed's stream only)
    transforms = copy.deepcopy(trainer.act_transforms)
    for t in transforms:
        t.set_seeds([trainer.seeds[seed_index]])
    act = ActPipeline(transforms)

    def sample(obs: torch.Tensor) -> torch.Tensor:
        return torch.multinomial(probs_fn(obs)[0], 1, generator=gen).squeeze(-1).unsqueeze(0)

    @torch.no_grad()
    def policy(td: TensorDictBase) -> TensorDictBase:
        # the act step shared with the trainer's rollouts: the incentives are computed on the
        # executed joint action (after a bypass), then the gift manipulations apply
        obs = td.get(keys.OBSERVATION).unsqueeze(0)  # [1, N, D]: one "seed"
        step = act(obs, sample, give)
        td.set(keys.ACTION, step.action[0])
        td.set(keys.INCENTIVE, step.incentive[0])
        return td

    return policy


class EvalVideoCallback(Callback):
    """At the end of training, film one evaluation episode of a robot room (seed 0).

    The GIF goes to ``run_dir/eval_episode.gif`` and, with the wandb logger, to the wandb run
    (offline) as a video.
    """

    def __init__(self, seed_index: int = 0) -> None:
        self.seed_index = seed_index
        self.path: Path | None = None

    def on_train_end(self, trainer: Trainer) -> None:
        if trainer.cfg.env.kind != "bullet_escape_room":
            log.info("eval_video: only robot rooms can be filmed; skipping for %s", trainer.cfg.env.kind)
            return
        from pimbot_rl.envs.bullet_room import record_episode
        from pimbot_rl.envs.registry import make_env

        e = trainer.cfg.env
        env = make_env(e.kind, **e.registry_kwargs())
        try:
            self.path = record_episode(
                env, seed_policy(trainer, self.seed_index), trainer.run_dir / "eval_episode.gif"
            )
        finally:
            env.close()
        for lg in trainer._loggers:
            if type(lg).__name__ == "WandbLogger":
                try:
                    import wandb

                    # a GIF file goes to wandb as is (no video encoder needed, works offline)
                    lg.experiment.log(
                        {"eval/episode": wandb.Video(str(self.path), format="gif")}, step=trainer.episode
                    )
                except Exception as err:  # a failed upload must not fail the run
                    log.warning("could not log the evaluation video to wandb: %s", err)
