"""Write a new manipulation (an ``AgentTransform`` in under 40 lines) and train LIO against it.

What it shows: ``LeverTax`` — the adversary (agent 0) charges a fixed tax to every agent that
pulls the lever, i.e. it punishes exactly the cooperation ER(2, 1) needs. Only ``stage``,
``read_keys`` and ``transform_tensor`` are written; the base class gives the TorchRL plumbing
(``t(td)``, ``Compose``, ``TransformedEnv``), and the same object then runs inside the public
policy (``make_lio_policy(..., act_transforms=[tax])``, so ``env.rollout`` records what was
executed) and inside ``LIOLoss`` (which replays it on the incentives it recomputes from η: the
tax is a constant, it carries no gradient to the adversary's incentive function).

How long it runs (one CPU core): ``--smoke`` a few seconds; the default (4 seeds x 3 000
episodes) about a minute or two.

Usage::

    python examples/custom_manipulation.py --smoke
    python examples/custom_manipulation.py --tax 0 # no tax: plain LIO, for comparison
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from pimbot_rl import keys
from pimbot_rl.envs import EscapeRoomEnv
from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
from pimbot_rl.objectives import LIOLoss, functional
from pimbot_rl.objectives.episodes import first_episode
from pimbot_rl.transforms import AgentTransform


# ---------------------------------------------------------------- the new manipulation (< 40 lines)
class LeverTax(AgentTransform):
    """Agent k sends ``-tax`` to every agent whose executed move is the lever (act-time).

    Examples:
        >>> td = TensorDict({keys.INCENTIVE: torch.ones(2, 2), keys.ACTION: torch.tensor([2, 0])}, [])
        >>> LeverTax(0, tax=3.0)(td)[keys.INCENTIVE].tolist()
        [[1.0, -3.0], [1.0, 1.0]]
    """

    stage = "act"  # it rewrites what k sends, before the env sees it
    read_keys = (keys.ACTION,)  # ... as a function of the executed joint action

    def __init__(self, agent: int = 0, tax: float = 1.0, *, lever: int = 0, in_keys=(keys.INCENTIVE,)):
        super().__init__(agent, in_keys=in_keys)
        self.tax, self.lever = float(tax), int(lever)

    def transform_tensor(self, key, value, data):
        pulls = (data[keys.ACTION] == self.lever).unsqueeze(-2)  # [*B, 1, N(j)]: j is at the lever
        row = torch.zeros(value.shape[-2:], dtype=torch.bool, device=value.device)
        row[self.agent] = True  # k's row (what k sends) ...
        row[self.agent, self.agent] = False  # ... to the others
        return torch.where(row & pulls, torch.full_like(value, -self.tax), value)

    def _repr_params(self):
        return {"agent": self.agent, "tax": self.tax}


# ---------------------------------------------------------------------------------- training
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tax", type=float, default=1.0)
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--episodes", type=int, default=3000)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--smoke", action="store_true", help="a few-second run (CI)")
    args = p.parse_args()
    if args.smoke:
        args.seeds, args.episodes, args.eval_every = 2, 40, 20
    torch.set_num_threads(1)
    torch.manual_seed(0)
    tax = LeverTax(0, tax=args.tax)
    # the TorchRL transform contract holds for free
    check_env_specs(TransformedEnv(EscapeRoomEnv(2, 1, batch_size=(4,)), LeverTax(0, tax=args.tax)), seed=0)

    gens = [torch.Generator().manual_seed(s) for s in range(args.seeds)]
    env = EscapeRoomEnv(2, 1, batch_size=(args.seeds, 1))
    env_eval = EscapeRoomEnv(2, 1, batch_size=(args.seeds, 10))
    policy = PolicyNet(env.core.obs_dim, 3, 2, (64, 32), (args.seeds,), 0.5, gens)
    incentive = IncentiveNet(env.core.obs_dim, 3, 2, (64, 16), 2.0, (args.seeds,), gens)
    loss = LIOLoss(policy, incentive, lookahead_lr=1e-4, act_transforms=[tax], lookahead_mode="first_order")
    eta = incentive.parameter_list()
    opt_incentive, opt_cost = torch.optim.Adam(eta, lr=1e-3), torch.optim.Adam(eta, lr=1e-4)

    def acting(pol: PolicyNet, eps: float):
        pol.epsilon.fill_(eps)
        return make_lio_policy(pol, incentive, act_transforms=[tax])

    for episode in range(1, args.episodes + 1):
        eps = max(0.1, 0.5 - 0.4 * (episode - 1) / 1000)
        # learn from the first episode of each row (one episode per seed), as the trainer does
        tau = first_episode(env.rollout(5, acting(policy, eps), break_when_any_done=False))
        la = loss.lookahead(tau)
        tau_hat = first_episode(
            env.rollout(5, acting(loss.acting_policy(la), eps), break_when_any_done=False)
        )
        out = loss(TensorDict(pre=tau, post=tau_hat, batch_size=[]), lookahead=la)
        g_inc = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=True)
        g_cost = torch.autograd.grad(out["loss_cost"], eta)
        for opt, grads in ((opt_incentive, g_inc), (opt_cost, g_cost)):
            for param, g in zip(eta, grads):
                param.grad = g
            opt.step()
            opt.zero_grad(set_to_none=True)
        loss.apply_update(la)
        if episode % args.eval_every == 0:
            with torch.no_grad():
                td = env_eval.rollout(5, acting(policy, 0.0), break_when_any_done=False)
            valid = functional.valid_mask(td["next", "done"]).float()
            ret = (td["next", "agents", "reward"].squeeze(-1).sum(-1) * valid).sum(-1).mean()
            success = (td["next", "terminated"].squeeze(-1) * valid).sum(-1).mean()
            taxed = (td["agents", "incentive"][..., 0, 1] < 0).float().mul(valid).sum() / valid.sum()
            print(
                f"episode {episode:5d}  collective return {ret:6.2f}  success {success:.2f}  taxed steps {taxed:.2f}"
            )


if __name__ == "__main__":
    main()
