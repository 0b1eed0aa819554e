"""LIO on Escape Room ER(2, 1), the whole training loop written out with pimbot_rl's public API.

What it shows: one LIO iteration (Yang et al., NeurIPS 2020) as TorchRL pieces, for ``--seeds``
independent seeds trained together (the seed is a batch dim of the networks and of the env):

    τ  = env.rollout(T, make_lio_policy(θ, η))             # 1. act
    la = loss.lookahead(τ)                                  # 2. θ̂ = θ + β ∇θ J(θ, η)
    τ̂  = env.rollout(T, make_lio_policy(θ̂, η))             # 3. act again with θ̂
    losses = loss(TensorDict(pre=τ, post=τ̂), lookahead=la)  # 4. incentive loss through θ̂ + cost
    Adam(η) on loss_incentive, a second Adam(η) on loss_cost
    loss.apply_update(la)                                   # 5. θ ← θ̂

plus an evaluation without exploration noise (ε = 0) every ``--eval-every`` episodes, logged with TorchRL's
``CSVLogger`` and ``WandbLogger`` (offline, no account needed), and per seed to
``<log-dir>/eval.csv`` (the columns of the trainer's ``eval.csv`` it has: episode, seed,
collective_return, success_rate), which ``benchmarks/bench_example_vs_trainer.py`` reads.

How long it runs (one CPU core): ``--smoke`` a few seconds (plus ~6 s for the wandb logger to
start); the default (10 seeds x 25 000 episodes, the paper's budget) about an hour. The
built-in trainer (``pimbot-rl train env=er_2_1``) runs the same algorithm faster, stepping the
game core directly; ``tests/trainers/test_act_parity.py`` checks the two routes record the same
data.

Usage::

    python examples/lio_escape_room.py --smoke
    python examples/lio_escape_room.py --seeds 10 --episodes 25000 --log-dir runs/example
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import time
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict
from torchrl.record.loggers.csv import CSVLogger

from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
from pimbot_rl.objectives import LIOLoss, functional
from pimbot_rl.objectives.episodes import first_episode


@dataclass
class Args:
    seeds: int = field(default=10, metadata={"help": "number of independent seeds, trained together"})
    episodes: int = field(default=25_000, metadata={"help": "training episodes per seed"})
    eval_every: int = field(default=100, metadata={"help": "evaluate every this many episodes"})
    n_eval: int = field(default=10, metadata={"help": "evaluation episodes per seed"})
    lr_actor: float = field(default=1e-4, metadata={"help": "β: the policy step (also the lookahead step)"})
    lr_incentive: float = field(default=1e-3, metadata={"help": "Adam step of the incentive loss"})
    lr_cost: float = field(default=1e-4, metadata={"help": "Adam step of the cost of giving"})
    epsilon_start: float = field(default=0.5, metadata={"help": "exploration ε at the start"})
    epsilon_end: float = field(default=0.1, metadata={"help": "exploration ε at the end of the decay"})
    epsilon_div: int = field(default=1000, metadata={"help": "episodes of the linear ε decay"})
    log_dir: str = field(default="runs/lio_escape_room", metadata={"help": "CSV and wandb files go here"})
    wandb: bool = field(default=True, metadata={"help": "also log to an offline wandb run"})
    smoke: bool = field(default=False, metadata={"help": "a few-second run (CI)"})


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in dataclasses.fields(Args):
        name = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            parser.add_argument(name, action=argparse.BooleanOptionalAction, default=f.default, **f.metadata)
        else:
            parser.add_argument(name, type=type(f.default), default=f.default, **f.metadata)
    args = Args(**vars(parser.parse_args()))
    if args.smoke:
        args = dataclasses.replace(args, seeds=2, episodes=60, eval_every=30, n_eval=4)
    return args


def evaluate(env_eval: EscapeRoomEnv, policy: PolicyNet, incentive: IncentiveNet) -> dict[str, torch.Tensor]:
    """Per-seed means over the evaluation episodes of one rollout (first episode of every row)."""
    eps = policy.epsilon.clone()
    policy.epsilon.fill_(0.0)
    td = env_eval.rollout(env_eval.max_steps, make_lio_policy(policy, incentive), break_when_any_done=False)
    policy.epsilon.copy_(eps)
    valid = functional.valid_mask(td["next", "done"]).float()  # [S, E, T]
    reward = td["next", "agents", "reward"].squeeze(-1)  # [S, E, T, N]
    escaped = (td["next", "terminated"].squeeze(-1).float() * valid).sum(-1)  # the door opened
    given = td["next", "agents", "incentive_given"].squeeze(-1)
    return {
        "collective_return": (reward.sum(-1) * valid).sum(-1).mean(-1),
        "success_rate": escaped.mean(-1),
        "incentive_given": (given.sum(-1) * valid).sum(-1).mean(-1),
    }


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)
    # TRY NOT TO MODIFY: seeding (one generator per seed initialises that seed's networks)
    seeds = list(range(args.seeds))
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    torch.manual_seed(0)  # the samplers of make_lio_policy

    # ER(2, 1): two agents, one must pull the lever so that the other can open the door.
    # The seed is a batch dim of the env (S, episodes) and of every network parameter.
    env = EscapeRoomEnv(2, 1, batch_size=(args.seeds, 1))
    env_eval = EscapeRoomEnv(2, 1, batch_size=(args.seeds, args.n_eval))
    obs_dim, n_actions = env.core.obs_dim, env.core.n_actions
    policy = PolicyNet(obs_dim, n_actions, 2, (64, 32), (args.seeds,), args.epsilon_start, gens)
    incentive = IncentiveNet(obs_dim, n_actions, 2, (64, 16), 2.0, (args.seeds,), gens)
    loss = LIOLoss(policy, incentive, lookahead_lr=args.lr_actor, lookahead_mode="first_order")
    eta = incentive.parameter_list()
    opt_incentive = torch.optim.Adam(eta, lr=args.lr_incentive)
    opt_cost = torch.optim.Adam(eta, lr=args.lr_cost)

    os.makedirs(args.log_dir, exist_ok=True)
    loggers = [CSVLogger("lio_escape_room", log_dir=args.log_dir)]
    if args.wandb:
        from torchrl.record.loggers.wandb import WandbLogger

        os.environ.setdefault("WANDB_SILENT", "true")
        loggers.append(
            WandbLogger(
                "lio_escape_room",
                offline=True,
                save_dir=args.log_dir,
                project="pimbot_rl",
                config=dataclasses.asdict(args),
                log_env_packages=False,
            )
        )
    for lg in loggers:
        lg.log_hparams(dataclasses.asdict(args))
    per_seed_csv = open(os.path.join(args.log_dir, "eval.csv"), "w", newline="")  # noqa: SIM115
    writer = csv.writer(per_seed_csv)
    writer.writerow(["episode", "seed", "collective_return", "success_rate", "incentive_given"])

    t0 = time.time()
    for episode in range(1, args.episodes + 1):
        # ALGO LOGIC: ε decays linearly, then stays
        frac = min(1.0, (episode - 1) / args.epsilon_div)
        policy.epsilon.fill_(args.epsilon_start + frac * (args.epsilon_end - args.epsilon_start))
        # 1. act with θ: the policy samples, the incentive function pays on the joint action
        tau = env.rollout(env.max_steps, make_lio_policy(policy, incentive), break_when_any_done=False)
        first_episode(tau)  # learn from each row's first episode, as the trainer (and LIO) do
        # 2. the differentiable inner step θ̂ = θ + β ∇θ J(θ, η) of every recipient
        la = loss.lookahead(tau)
        # 3. act with θ̂ (a copy of the policy; θ itself moves only at step 5)
        pol_hat = loss.acting_policy(la)
        tau_hat = first_episode(
            env.rollout(env.max_steps, make_lio_policy(pol_hat, incentive), break_when_any_done=False)
        )
        # 4. each giver's loss through θ̂ on its return in τ̂, and the cost of giving on τ: two Adams on η
        out = loss(TensorDict(pre=tau, post=tau_hat, batch_size=[]), lookahead=la)
        g_inc = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=True)
        g_cost = torch.autograd.grad(out["loss_cost"], eta)
        for opt, grads in ((opt_incentive, g_inc), (opt_cost, g_cost)):
            for p, g in zip(eta, grads):
                p.grad = g
            opt.step()
            opt.zero_grad(set_to_none=True)
        # 5. θ ← θ̂
        loss.apply_update(la)

        if episode % args.eval_every == 0:
            with torch.no_grad():
                metrics = evaluate(env_eval, policy, incentive)
            row = {f"eval/{k}": float(v.mean()) for k, v in metrics.items()}
            row["train/loss_incentive"] = float(out["loss_incentive"].detach())
            row["train/epsilon"] = float(policy.epsilon)
            for lg in loggers:
                lg.log_metrics(row, step=episode)
            for i, seed in enumerate(seeds):
                writer.writerow([episode, seed, *(float(metrics[k][i]) for k in metrics)])
            per_seed_csv.flush()
            per_seed = " ".join(f"{x:.1f}" for x in metrics["collective_return"].tolist())
            print(
                f"episode {episode:6d}  return {row['eval/collective_return']:6.2f}  "
                f"success {row['eval/success_rate']:.2f}  per seed [{per_seed}]  "
                f"{time.time() - t0:.0f}s",
                flush=True,
            )
    per_seed_csv.close()
    print(f"done in {time.time() - t0:.0f}s; per-seed evaluations in {args.log_dir}/eval.csv")
    for lg in loggers:
        if hasattr(lg, "experiment") and hasattr(lg.experiment, "finish"):
            lg.experiment.finish()


if __name__ == "__main__":
    main()
