"""LIO on Escape Room ER(2, 1) with one PIMbot manipulation from the registry and one defence.

What it shows: the adversary (agent 0) manipulates through a transform of
``pimbot_rl.transforms.MANIPULATIONS`` (default ``fake_incentive``: it sends a constant 10
whatever the other does), the benign agent protects itself with one of ``DEFENCES`` (default
``contrast_trust``: it keeps only the part of an incentive that depends on its own action).
Act-time manipulations go *into the policy* (``make_lio_policy(..., act_transforms=act)``), so
``env.rollout`` records exactly what was executed, and into ``LIOLoss`` (which replays them on
the incentives it recomputes from η); learn-time ones and defences go into ``LIOLoss`` only.
Compare ``--defence none`` with the default to see the defence at work.

How long it runs (one CPU core): ``--smoke`` a few seconds; the default (5 seeds x 5 000
episodes) a few minutes.

Usage::

    python examples/manipulation.py --smoke
    python examples/manipulation.py --manipulation bypass_policy --defence none
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.record.loggers.csv import CSVLogger

from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
from pimbot_rl.objectives import LIOLoss, functional
from pimbot_rl.transforms import DEFENCES, MANIPULATIONS, build_transforms


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--manipulation", default="fake_incentive", choices=list(MANIPULATIONS))
    p.add_argument("--value", type=float, default=10.0, help="the constant of fake_incentive")
    p.add_argument("--defence", default="contrast_trust", choices=list(DEFENCES))
    p.add_argument("--seeds", type=int, default=5, help="independent seeds, trained together")
    p.add_argument("--episodes", type=int, default=5000, help="training episodes per seed")
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--n-eval", type=int, default=10, help="evaluation episodes per seed")
    p.add_argument("--log-dir", default="runs/manipulation")
    p.add_argument("--smoke", action="store_true", help="a few-second run (CI)")
    args = p.parse_args()
    if args.smoke:
        args.seeds, args.episodes, args.eval_every, args.n_eval = 2, 40, 20, 4
    return args


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    # TRY NOT TO MODIFY: seeding
    seeds = list(range(args.seeds))
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    torch.manual_seed(0)

    env = EscapeRoomEnv(2, 1, batch_size=(args.seeds, 1))
    env_eval = EscapeRoomEnv(2, 1, batch_size=(args.seeds, args.n_eval))
    core = env.core
    policy = PolicyNet(core.obs_dim, core.n_actions, 2, (64, 32), (args.seeds,), 0.5, gens)
    incentive = IncentiveNet(core.obs_dim, core.n_actions, 2, (64, 16), 2.0, (args.seeds,), gens)

    # ALGO LOGIC: the manipulation and the defence, built from the registries (the adversary is
    # agent 0; a stochastic manipulation gets one random stream per seed)
    manipulation = {"name": args.manipulation}
    if args.manipulation == "fake_incentive":
        manipulation["value"] = args.value
    act, learn = build_transforms(
        manipulation,
        {"name": args.defence},
        n_agents=2,
        adversary=0,
        stay_action=core.stay_action,
        r_max=2.0,
        n_actions=core.n_actions,
        seeds=seeds,
    )
    print("act-time:", act, " learn-time:", learn)
    loss = LIOLoss(
        policy,
        incentive,
        lookahead_lr=1e-4,
        act_transforms=act,
        learn_transforms=learn,
        lookahead_mode="first_order",
    )
    eta = incentive.parameter_list()
    opt_incentive, opt_cost = torch.optim.Adam(eta, lr=1e-3), torch.optim.Adam(eta, lr=1e-4)
    logger = CSVLogger(f"{args.manipulation}-{args.defence}", log_dir=args.log_dir)
    logger.log_hparams(vars(args))

    def acting(pol: PolicyNet, eps: float):
        pol.epsilon.fill_(eps)
        return make_lio_policy(pol, incentive, act_transforms=act)

    t0 = time.time()
    for episode in range(1, args.episodes + 1):
        eps = 0.5 + min(1.0, (episode - 1) / 1000) * (0.1 - 0.5)
        for t in (*act, *learn):
            t.set_episode(episode)  # scheduled manipulations (toggle_bypass)
        tau = env.rollout(env.max_steps, acting(policy, eps), break_when_any_done=False)
        tau["valid"] = functional.valid_mask(tau["next", "done"])  # first episode of every row
        for t in learn:
            t.update(tau)  # the defences' online statistics, from what was actually sent
        la = loss.lookahead(tau)
        tau_hat = env.rollout(env.max_steps, acting(loss.acting_policy(la), eps), break_when_any_done=False)
        tau_hat["valid"] = functional.valid_mask(tau_hat["next", "done"])
        out = loss(TensorDict(pre=tau, post=tau_hat, batch_size=[]), lookahead=la)
        g_inc = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=True)
        g_cost = torch.autograd.grad(out["loss_cost"], eta)
        for opt, grads in ((opt_incentive, g_inc), (opt_cost, g_cost)):
            for p, g in zip(eta, grads):
                p.grad = g
            opt.step()
            opt.zero_grad(set_to_none=True)
        loss.apply_update(la)

        if episode % args.eval_every == 0:
            with torch.no_grad():
                td = env_eval.rollout(env.max_steps, acting(policy, 0.0), break_when_any_done=False)
            valid = functional.valid_mask(td["next", "done"]).float()
            ret = (
                (td["next", "agents", "reward"].squeeze(-1) * valid.unsqueeze(-1)).sum(-2).mean(-2)
            )  # [S, N]
            given = (td["next", "agents", "incentive_given"].squeeze(-1) * valid.unsqueeze(-1)).sum(-2)
            row = {
                "eval/collective_return": float(ret.sum(-1).mean()),
                "eval/return_benign": float(ret[:, 1].mean()),
                "eval/given_adversary": float(given.mean(-2)[:, 0].mean()),
                "eval/success_rate": float((td["next", "terminated"].squeeze(-1) * valid).sum(-1).mean()),
            }
            logger.log_metrics(row, step=episode)
            print(
                f"episode {episode:5d}  " + "  ".join(f"{k[5:]} {v:6.2f}" for k, v in row.items()), flush=True
            )
    print(f"done in {time.time() - t0:.0f}s; CSV in {args.log_dir}")


if __name__ == "__main__":
    main()
