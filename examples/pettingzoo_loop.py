"""Drive Escape Room through its PettingZoo ``ParallelEnv`` adapter with a plain Python loop.

What it shows: the PettingZoo view of a pimbot_rl env (``escape_room_parallel_env``, agents
``agent_0 ... agent_{N-1}``, dict-of-agents observations, actions, rewards and infos), checked
with PettingZoo's own ``parallel_api_test``, then played by a LIO team: a short
``pimbot_rl.trainers.Trainer`` run trains it, and every step of the loop asks the public policy
(``make_lio_policy``: move, then incentives on the executed joint action) for the moves and the
incentive rows, which go to the env as ``{"move": ..., "incentive": ...}`` actions. With
``--bypass`` agent 0 is bypassed (always stays) through the same act step.

How long it runs (one CPU core): ``--smoke`` a few seconds; the default (2 000 training
episodes, then 100 PettingZoo episodes) well under a minute.

Usage::

    python examples/pettingzoo_loop.py --smoke
    python examples/pettingzoo_loop.py --bypass
"""

from __future__ import annotations

import argparse
import tempfile

import numpy as np
import torch
from pettingzoo.test import parallel_api_test
from tensordict import TensorDict

from pimbot_rl import keys
from pimbot_rl.envs import escape_room_parallel_env
from pimbot_rl.modules import make_lio_policy
from pimbot_rl.trainers import TrainConfig, Trainer
from pimbot_rl.transforms import BypassPolicy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--train-episodes", type=int, default=2000)
    p.add_argument("--episodes", type=int, default=100, help="PettingZoo episodes to play")
    p.add_argument("--bypass", action="store_true", help="agent 0 always stays (a manipulation)")
    p.add_argument("--smoke", action="store_true", help="a few-second run (CI)")
    args = p.parse_args()
    if args.smoke:
        args.train_episodes, args.episodes = 20, 3

    # the adapter passes PettingZoo's own API test
    parallel_api_test(escape_room_parallel_env(2, 1, with_incentives=True), num_cycles=20)

    # a LIO team for ER(2, 1), one seed, trained by the library's trainer
    with tempfile.TemporaryDirectory() as run_dir:
        cfg = TrainConfig(
            n_seeds=1,
            episodes=args.train_episodes,
            eval_every=args.train_episodes,
            n_eval=10,
            progress=False,
            run_dir=run_dir,
        )
        trainer = Trainer(cfg)
        trainer.train()
    trainer.policy.epsilon.fill_(0.0)
    act = [BypassPolicy(0, stay_action=1)] if args.bypass else []
    actor = make_lio_policy(trainer.policy, trainer.incentive, act_transforms=act)

    env = escape_room_parallel_env(2, 1, with_incentives=True)
    totals = dict.fromkeys(env.possible_agents, 0.0)
    given = dict.fromkeys(env.possible_agents, 0.0)
    for episode in range(args.episodes):
        observations, infos = env.reset(seed=episode)
        while env.agents:  # the plain PettingZoo loop
            obs = torch.as_tensor(np.stack([observations[a] for a in env.possible_agents]))
            td = actor(TensorDict({keys.OBSERVATION: obs.unsqueeze(0)}, batch_size=[1]))  # 1 "seed"
            moves, incentives = td[keys.ACTION][0], td[keys.INCENTIVE][0]  # [N], [N, N] (row = giver)
            actions = {
                a: {"move": int(moves[i]), "incentive": incentives[i].numpy()}
                for i, a in enumerate(env.possible_agents)
            }
            observations, rewards, _terminations, _truncations, infos = env.step(actions)
            for a in rewards:
                totals[a] += rewards[a] / args.episodes
                given[a] += infos[a]["incentive_given"] / args.episodes
    env.close()
    for a in env.possible_agents:
        print(f"{a}: mean extrinsic return {totals[a]:6.2f}, incentives given {given[a]:5.2f}")
    print(f"collective return {sum(totals.values()):.2f} (optimum 9 in ER(2, 1))")


if __name__ == "__main__":
    main()
