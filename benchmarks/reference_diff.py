"""Differential test of our LIO learner against the authors' TF1 reference code (issue 11).

Two processes, data through ``.npz`` files: the TF half (:mod:`benchmarks._reference_side`, run
with ``--tf-python``) drives the reference's own agents, env and ``run_episode`` and dumps its
trajectories and parameters; this half (our venv) loads the same weights into
:class:`~pimbot_rl.modules.PolicyNet` / :class:`~pimbot_rl.modules.IncentiveNet`, feeds the
reference's trajectories τ, τ̂ through our update and compares.

Usage (the TF side needs a venv with ``tensorflow-cpu==2.15.1`` and ``numpy<2``)::

    python benchmarks/reference_diff.py --reference /work/ref/greedy_agent \\
        --tf-python /work/ref/tfenv/bin/python --work /work/ref/out \\
        [--checks one,lockstep,trainer,rollout,race] [--iters 200] [--report out.json]

Checks (``--checks``, comma separated; the default set is the first five):
    one         one iteration from identical weights and trajectories: θ̂ after the policy step
                and η after the incentive + cost steps, max |ours - ref| per tensor, for ER(2,1)
                LIO, ER(2,1) partial communication (adversary 0) and ER(4,2) LIO.
    lockstep    ``--iters`` iterations of the reference; ours replays its τ, τ̂ every iteration,
                free-running from the same init, and reset to the reference's parameters before
                every iteration (one-step error); drift every ``--print-every`` iterations.
    trainer     ``Trainer.iteration`` itself (algorithm=lio_reference and algorithm=lio), its
                rollouts replaced by the reference's τ, τ̂: θ, η after every iteration.
    rollout     identical parameters and observations: action probabilities (training ε and
                ε = 0, θ and θ̂ networks) and incentives; our env core replayed on the
                reference's actions and incentives (observations, rewards, termination);
                sampling statistics of both against the exact episode distribution.
    race        the reference's combined ``sess.run([reward_op, cost_op])`` repeated from one
                state: how far η spreads, against the clean two-step version.
    race_order  which op order the racy step realises (cost first, incentive first, a lost write).
    race_bias   over a long racy run (``--iters``, ``--ref-threads 0``): is the racy step's
                deviation from the clean step biased along the incentive or the cost step?
    late        lockstep on a late segment (``--late-from``, ``--late-iters``), the reference's
                Adam slots carried over into ours.
    vector      3 reference runs replayed by one Trainer with 3 vectorised seeds.
    e2e         our whole Trainer (own rollouts) from a reference run's initial weights.
    init, replicas
                our Trainer (algorithm=lio_reference) from the reference's initialisations
                (TF seeds ``--seed``..) or from ours (``--replica-source ours``), LIO vs PC
                convergence per initialisation and sampling replica.

The reference's incentive step: ``--ref-step clean`` (default; both gradients at the same η,
then the two Adam updates in separate ``sess.run`` calls) or ``racy`` (its own combined
``sess.run``); ``--ref-threads`` sets TF's thread pools (1, deterministic, by default; 0 = TF's
default, as the reference runs).

Our update comes in variants (``--variants``):
    asis      what ``Trainer.iteration`` did before issue 11: LIOLoss (first-order lookahead,
              policy ε in the outer log π, cost in incentive units) + two torch Adams.
    matched_fo  as matched with the first-order lookahead (the trainer's default), N = 2 only.
    matched   our LIOLoss lookahead with the reference's choices: outer ε = 0, cost in sigmoid
              units, TF1 Adam ε placement; ``own`` updates for N = 2, the reference's
              sequential ``coupled`` updates for N > 2 (one Adam per giver over every η and the
              recipients' θ). Uses ``pimbot_rl.objectives.IncentiveUpdater`` when it exists
              (``--api new``), else an implementation in this file (``--api local``).
"""

from __future__ import annotations

import argparse
import inspect
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from pimbot_rl.envs.escape_room import EscapeRoomCore
from pimbot_rl.modules.lio import IncentiveNet, PolicyNet
from pimbot_rl.objectives import functional as F
from pimbot_rl.objectives.lio import LIOLoss
from pimbot_rl.transforms.manipulations import PartialCommunication

HERE = Path(__file__).resolve().parent
R_MAX, GAMMA, LR_ACTOR, LR_INC, LR_COST, ENTROPY = 2.0, 0.99, 1e-4, 1e-3, 1e-4, 0.01
POL_NAMES = ["h1.W", "h1.b", "h2.W", "h2.b", "out.W", "out.b"]
INC_NAMES = ["h1.W", "h1.b", "h2.W", "h2.b", "out.W"]
CASES = {
    "er21_lio": {"n": 2, "m": 1, "greedy": 0},
    "er21_pc": {"n": 2, "m": 1, "greedy": 1},
    "er42_lio": {"n": 4, "m": 2, "greedy": 0},
}


# ----------------------------------------------------------------------------- TF half
def tf_run(args, mode: str, out: Path, case: dict, **kw) -> dict:
    cmd = [
        args.tf_python,
        str(HERE / "_reference_side.py"),
        mode,
        "--reference",
        args.reference,
        "--out",
        str(out),
        "--n-agents",
        str(case["n"]),
        "--min-lever",
        str(case["m"]),
        "--greedy",
        str(case["greedy"]),
        "--seed",
        str(args.seed),
    ]
    if mode == "train":
        kw = {"step": args.ref_step, "threads": args.ref_threads, **kw}
    for k, v in kw.items():
        cmd += ["--" + k.replace("_", "-"), str(v)]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stderr[-4000:])
        raise RuntimeError(f"reference side failed: {' '.join(cmd)}")
    print(f"  [tf {mode} {time.perf_counter() - t0:.1f}s] {out.name}", flush=True)
    return dict(np.load(out))


# ----------------------------------------------------------------------------- our nets
def build_nets(n: int, m: int, dtype):
    core = EscapeRoomCore(n, m)
    pol = PolicyNet(core.obs_dim, 3, n, (64, 32), (1,), epsilon=0.5).to(dtype)
    inc = IncentiveNet(core.obs_dim, 3, n, (64, 16), R_MAX, (1,)).to(dtype)
    return core, pol, inc


def ref_params(d: dict, group: str, prefix: str, it: int | None = None) -> list[np.ndarray]:
    """Reference parameters ``[N, ...]`` per layer (``it``: row of a per-iteration dump)."""
    n_layers = 5 if group == "eta" else 6
    out = []
    for l in range(n_layers):
        x = d[f"{prefix}{group}_{l}"]
        out.append(x if it is None else x[it])
    return out


def set_params(net, arrays):
    with torch.no_grad():
        for p, a in zip(net.parameter_list(), arrays):
            p.copy_(torch.as_tensor(np.asarray(a)).to(p.dtype).view(p.shape))


def as_np(params) -> list[np.ndarray]:
    return [p.detach().double().cpu().numpy().reshape(p.shape[1:]) for p in params]  # drop S=1


def to_ref_arrays(d: dict, it: int, hat: bool):
    s = "_hat" if hat else ""
    t = int(d["t" + s][it])
    return (d["obs" + s][it, :t], d["action" + s][it, :t], d["reward" + s][it, :t], d["given" + s][it, :t], t)


def make_td(d: dict, it: int, hat: bool, dtype) -> TensorDict:
    """Reference buffers -> our rollout layout ``[S=1, E=1, T, ...]``."""
    obs, action, reward, given, t = to_ref_arrays(d, it, hat)
    n = obs.shape[1]
    done = torch.zeros(1, 1, t, 1, dtype=torch.bool)
    done[..., -1, :] = True
    full = (1, 1, t)
    return TensorDict(
        {
            "agents": TensorDict(
                {
                    "observation": torch.as_tensor(obs, dtype=dtype).view(*full, n, -1),
                    "action": torch.as_tensor(action, dtype=torch.int64).view(*full, n),
                    "incentive": torch.as_tensor(given, dtype=dtype).view(*full, n, n),
                },
                batch_size=(*full, n),
            ),
            "next": TensorDict(
                {
                    "agents": TensorDict(
                        {"reward": torch.as_tensor(reward, dtype=dtype).view(*full, n, 1)},
                        batch_size=(*full, n),
                    ),
                    "done": done,
                },
                batch_size=full,
            ),
            "valid": torch.ones(full, dtype=torch.bool),
        },
        batch_size=full,
    )


# ----------------------------------------------------------------------------- TF1 Adam
class TFAdam:
    """TF1 ``AdamOptimizer`` on a list of tensors: ε outside sqrt(v), bias correction in the step
    size, the β powers kept (and rounded) in float32 as TF keeps them."""

    def __init__(self, params, lr, b1=0.9, b2=0.999, eps=1e-8):
        self.params, self.lr, self.b1, self.b2, self.eps = list(params), lr, b1, b2, eps
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.b1p, self.b2p = np.float32(b1), np.float32(b2)

    @torch.no_grad()
    def step(self, grads):
        one = np.float32(1.0)
        lr_t = float(np.float32(self.lr) * np.sqrt(one - self.b2p) / (one - self.b1p))
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            p.sub_(lr_t * m / (v.sqrt() + self.eps))
        self.b1p, self.b2p = (
            np.float32(self.b1p * np.float32(self.b1)),
            np.float32(self.b2p * np.float32(self.b2)),
        )


def _theta_hat_logp(loss: LIOLoss, theta_hat, obs_h, action_h, eps_outer):
    p = loss.n_param_dims
    probs = loss.policy_net.functional(theta_hat, obs_h.unsqueeze(0), epsilon=eps_outer, n_param_dims=p + 1)
    logp, _ = F.log_prob_and_entropy(probs, action_h.unsqueeze(0).expand(probs.shape[0], *action_h.shape))
    return logp[0]  # [*P, E, T, N(j)]


def outer_loss_i(loss: LIOLoss, theta_hat, post: TensorDict, i: int, eps_outer: float) -> torch.Tensor:
    """loss_i = -Σ_{j≠i} Σ_t log π_θ̂j(â^j_t) · G^{i,env}_t(τ̂) (one giver)."""
    obs_h, action_h, reward_h, valid_h = loss._read(post)
    logp = _theta_hat_logp(loss, theta_hat, obs_h, action_h, eps_outer) * valid_h.unsqueeze(-1)
    ret = F.discounted_returns(reward_h, loss.gamma, valid_h)[..., i]  # [*P, E, T]
    others = logp.sum(-1) - logp[..., i]
    return -(others * ret).sum()


def cost_i(loss: LIOLoss, inc: torch.Tensor, tau: TensorDict, i: int, units: str) -> torch.Tensor:
    """Σ_t γ^t Σ_{j≠i} |r_ηi^j(t)| on τ (``units="sigmoid"``: before the ×R_max)."""
    _, _, _, valid = loss._read(tau)
    row = inc[..., i, :]  # [*P, E, T, N]
    disc = F.discount_weights(row.shape[-2], loss.gamma, row.dtype, row.device)
    c = (row.abs().sum(-1) * disc * valid).sum()
    return c / R_MAX if units == "sigmoid" else c


# ----------------------------------------------------------------------------- our learner
class Ours:
    """Our learner on given trajectories. ``variant``: asis | matched."""

    def __init__(self, case: dict, variant: str, dtype=torch.float32, api: str = "auto"):
        self.n, self.variant, self.dtype = case["n"], variant, dtype
        self.core, self.pol, self.inc = build_nets(case["n"], case["m"], dtype)
        learn = [PartialCommunication(0)] if case["greedy"] else []
        self.coupled = variant.startswith("matched") and self.n > 2
        kw = {
            "lookahead_lr": LR_ACTOR,
            "gamma": GAMMA,
            "entropy_coeff": ENTROPY,
            "cost_coeff": 1.0,
            "learn_transforms": learn,
        }
        self.api = "local"
        new_api = "outer_epsilon" in inspect.signature(LIOLoss.__init__).parameters
        try:
            from pimbot_rl.objectives import updates as _upd

            new_api = new_api and hasattr(_upd, "IncentiveUpdater")
        except Exception:
            new_api = False
        if variant == "asis":
            self.loss = LIOLoss(self.pol, self.inc, lookahead_mode="first_order", **kw)
            eta = self.inc.parameter_list()
            self.opt_inc = torch.optim.Adam(eta, lr=LR_INC)
            self.opt_cost = torch.optim.Adam(eta, lr=LR_COST)
        elif new_api and api in ("auto", "new"):
            from pimbot_rl.objectives.updates import IncentiveUpdater

            self.api = "new"
            mode = "coupled" if self.coupled else "own"
            # matched_fo: the first-order lookahead the trainer uses (own updates only)
            la_mode = "first_order" if variant == "matched_fo" and not self.coupled else "create_graph"
            self.loss = LIOLoss(
                self.pol,
                self.inc,
                lookahead_mode=la_mode,
                incentive_update=mode,
                outer_epsilon=0.0,
                cost_units="sigmoid",
                **kw,
            )
            self.updater = (
                IncentiveUpdater(
                    self.loss, lr_incentive=LR_INC, lr_cost=LR_COST, mode=mode, adam_eps_style="tf"
                )
                if "mode" in inspect.signature(IncentiveUpdater.__init__).parameters
                else IncentiveUpdater(self.loss, lr_incentive=LR_INC, lr_cost=LR_COST, adam_eps_style="tf")
            )
        else:
            if api == "new":
                raise RuntimeError("--api new: LIOLoss(outer_epsilon=...) / IncentiveUpdater not available")
            self.loss = LIOLoss(
                self.pol,
                self.inc,
                lookahead_mode="create_graph",
                separate_givers=False if self.coupled else None,
                **kw,
            )
            eta = self.inc.parameter_list()
            theta = self.pol.parameter_list()
            if self.coupled:  # one Adam per giver over every η and θ (TF minimize with no var_list)
                self.opt_inc = [TFAdam(eta + theta, LR_INC) for _ in range(self.n)]
                self.opt_cost = [TFAdam(eta, LR_COST) for _ in range(self.n)]
            else:
                self.opt_inc = TFAdam(eta, LR_INC)
                self.opt_cost = TFAdam(eta, LR_COST)
        self.loss.diagnostics = False

    def load(self, theta, eta):
        set_params(self.pol, theta)
        set_params(self.inc, eta)

    def params(self):
        return as_np(self.pol.parameter_list()), as_np(self.inc.parameter_list())

    def iterate(self, tau: TensorDict, tau_hat: TensorDict, eps: float):
        """One LIO iteration on the given τ, τ̂; returns θ̂ (as numpy) and the η gradients."""
        self.pol.epsilon.fill_(eps)
        eta = self.inc.parameter_list()
        theta = self.pol.parameter_list()
        info = {}
        if self.variant == "asis":
            la = self.loss.lookahead(tau)
            out = self.loss(TensorDict(pre=tau, post=tau_hat, batch_size=[]), lookahead=la)
            g_inc = torch.autograd.grad(out["loss_incentive"], eta, retain_graph=True)
            g_cost = torch.autograd.grad(out["loss_cost"], eta)
            for opt, gs in ((self.opt_inc, g_inc), (self.opt_cost, g_cost)):
                for p, g in zip(eta, gs):
                    p.grad = g
                opt.step()
            for p in eta:
                p.grad = None
            info["ginc"], info["gcost"] = g_inc, g_cost
        elif self.api == "new":
            la = self.loss.lookahead(tau, differentiable=not self.coupled)
            info["losses"] = self.updater.step(tau, tau_hat, la)
        else:
            la = self.loss.lookahead(tau)
            if not self.coupled:
                theta_hat = la.model_params
                total = sum(outer_loss_i(self.loss, theta_hat, tau_hat, i, 0.0) for i in range(self.n))
                g_inc = torch.autograd.grad(total, eta, retain_graph=True)
                inc = self.loss.recompute_incentive(tau)
                c = sum(cost_i(self.loss, inc, tau, i, "sigmoid") for i in range(self.n))
                g_cost = torch.autograd.grad(c, eta)
                self.opt_inc.step(g_inc)
                self.opt_cost.step(g_cost)
                info["ginc"], info["gcost"] = g_inc, g_cost
            else:
                for i in range(self.n):  # sequential: giver i at the η and θ the previous ones left
                    la_i = self.loss.lookahead(tau)
                    li = outer_loss_i(self.loss, la_i.model_params, tau_hat, i, 0.0)
                    gs = torch.autograd.grad(li, eta + theta, retain_graph=True, allow_unused=True)
                    gs = [torch.zeros_like(p) if g is None else g for p, g in zip(eta + theta, gs)]
                    ci = cost_i(self.loss, la_i.incentive, tau, i, "sigmoid")
                    gc = torch.autograd.grad(ci, eta)
                    self.opt_inc[i].step(gs)
                    self.opt_cost[i].step(gc)
                    info[f"ginc{i}"] = gs[: len(eta)]
        theta_hat = [t.detach().clone() for t in la.next_params]
        self.loss.apply_update(la)
        return as_np(theta_hat), info


# ----------------------------------------------------------------------------- comparisons
def max_diffs(ours: list[np.ndarray], ref: list[np.ndarray]) -> list[float]:
    return [
        float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
        for a, b in zip(ours, ref)
    ]


def fmt(xs) -> str:
    return " ".join(f"{x:.1e}" for x in xs)


def check_one(args, report):
    print("== one iteration", flush=True)
    res = {}
    for name, case in CASES.items():
        d = tf_run(args, "train", Path(args.work) / f"one_{name}.npz", case, iters=1)
        init_t, init_e = ref_params(d, "theta_main", "init_"), ref_params(d, "eta", "init_")
        ref_hat = ref_params(d, "theta_prime", "after_hat_", 0)
        ref_eta = ref_params(d, "eta", "after_", 0)
        step = max(float(np.max(np.abs(a - b))) for a, b in zip(ref_eta, init_e))
        res[name] = {"eta_step_max": step}
        for variant in args.variants:
            for dtype in (torch.float32, torch.float64):
                ours = Ours(case, variant, dtype, args.api)
                ours.load(init_t, init_e)
                th, _ = ours.iterate(
                    make_td(d, 0, False, dtype), make_td(d, 0, True, dtype), float(d["eps"][0])
                )
                _, eta = ours.params()
                dt, de = max_diffs(th, ref_hat), max_diffs(eta, ref_eta)
                key = f"{variant}/{str(dtype)[6:]}"
                res[name][key] = {"theta_hat": dt, "eta": de, "api": ours.api}
                print(
                    f"  {name:9s} {key:16s} θ̂ [{fmt(dt)}]  η [{fmt(de)}]  (η step {step:.1e}, api {ours.api})"
                )
    report["one"] = res


def drift(args, case_name, d, variant, reset: bool, dtype=torch.float32):
    case = CASES[case_name]
    ours = Ours(case, variant, dtype, args.api)
    ours.load(ref_params(d, "theta_main", "init_"), ref_params(d, "eta", "init_"))
    k = len(d["eps"])
    rows = []
    for it in range(k):
        if reset and it > 0:
            ours.load(ref_params(d, "theta_main", "after_", it - 1), ref_params(d, "eta", "after_", it - 1))
        ours.iterate(make_td(d, it, False, dtype), make_td(d, it, True, dtype), float(d["eps"][it]))
        th, eta = ours.params()
        dt = max_diffs(th, ref_params(d, "theta_main", "after_", it))
        de = max_diffs(eta, ref_params(d, "eta", "after_", it))
        rows.append((dt, de))
    return rows


def check_lockstep(args, report):
    print(f"== lockstep ({args.iters} iterations)", flush=True)
    res = {}
    for name in args.lockstep_cases:
        path = Path(args.work) / f"lock_{name}_{args.ref_step}_t{args.ref_threads}_{args.iters}.npz"
        d = tf_run(args, "train", path, CASES[name], iters=args.iters)
        res[name] = {}
        # the reference's own per-iteration η step, for scale
        e_prev = ref_params(d, "eta", "init_")
        steps = []
        for it in range(args.iters):
            e = ref_params(d, "eta", "after_", it)
            steps.append(max(float(np.max(np.abs(a - b))) for a, b in zip(e, e_prev)))
            e_prev = e
        res[name]["ref_eta_step"] = steps
        for variant in args.variants:
            for reset in (False, True):
                rows = drift(args, name, d, variant, reset)
                tag = f"{variant}/{'reset' if reset else 'free'}"
                res[name][tag] = rows
                print(f"  {name} {tag}")
                for it in [*list(range(0, args.iters, args.print_every)), args.iters - 1]:
                    dt, de = rows[it]
                    print(f"    it {it + 1:4d}  θ [{fmt(dt)}]  η [{fmt(de)}]  (ref η step {steps[it]:.1e})")
    report["lockstep"] = res


def check_race(args, report):
    print("== race of sess.run([reward_op, cost_op])", flush=True)
    res = {}
    for name in ("er21_lio", "er42_lio"):
        for threads in (0, 1):
            d = tf_run(
                args,
                "race",
                Path(args.work) / f"race_{name}_{threads}.npz",
                CASES[name],
                iters=args.race_warmup,
                repeats=args.repeats,
                threads=threads,
            )
            out = {}
            for l in range(5):
                clean, racy = d[f"clean_eta_{l}"], d[f"racy_eta_{l}"]
                before = d[f"before_eta_{l}"]
                out[INC_NAMES[l]] = {
                    "clean_spread": float(np.max(np.abs(clean - clean[0]))),
                    "racy_spread": float(np.max(np.abs(racy - racy[0]))),
                    "racy_vs_clean": float(np.max(np.abs(racy - clean[0]))),
                    "step": float(np.max(np.abs(clean[0] - before))),
                }
            res[f"{name}/threads={threads or 'default'}"] = out
            worst = {k: max(v[k] for v in out.values()) for k in next(iter(out.values()))}
            print(
                f"  {name} threads={threads or 'default'}: "
                + ", ".join(f"{k} {v:.1e}" for k, v in worst.items())
            )
    report["race"] = res


def _ordered_step(ours: Ours, tau, tau_hat, eps: float, order: str):
    """One ER(2,1) iteration of the local reference-matched update with a given op order.

    ``clean``: both gradients at η, then both steps; ``cost_first``: the cost step is applied
    before the incentive gradient is taken; ``inc_first``: the incentive step before the cost
    gradient; ``lost_cost`` / ``lost_inc``: both gradients at η and both Adams update their
    moments, but one of the two writes to η is lost (a read-modify-write race).
    """
    ours.pol.epsilon.fill_(eps)
    eta = ours.inc.parameter_list()
    n = ours.n

    def g_inc():
        la = ours.loss.lookahead(tau)
        total = sum(outer_loss_i(ours.loss, la.model_params, tau_hat, i, 0.0) for i in range(n))
        return la, torch.autograd.grad(total, eta)

    def g_cost():
        inc = ours.loss.recompute_incentive(tau)
        return torch.autograd.grad(sum(cost_i(ours.loss, inc, tau, i, "sigmoid") for i in range(n)), eta)

    if order == "cost_first":
        ours.opt_cost.step(g_cost())
        la, gi = g_inc()
        ours.opt_inc.step(gi)
    elif order == "inc_first":
        la, gi = g_inc()
        ours.opt_inc.step(gi)
        ours.opt_cost.step(g_cost())
    else:
        la, gi = g_inc()
        gc = g_cost()
        before = [p.detach().clone() for p in eta]
        ours.opt_inc.step(gi)
        after_inc = [p.detach().clone() for p in eta]
        ours.opt_cost.step(gc)
        if order in ("lost_cost", "lost_inc"):
            with torch.no_grad():
                for p, b, a in zip(eta, before, after_inc):
                    p.copy_(a if order == "lost_cost" else p - (a - b))
    ours.loss.apply_update(la)


def check_race_order(args, report):
    """Which op order the reference's racy step realises (ER(2,1), from the racy dumps)."""
    print("== race: which order does the combined sess.run realise?", flush=True)
    res = {}
    for threads in (1, 0):
        a = argparse.Namespace(**{**vars(args), "ref_step": "racy", "ref_threads": threads})
        path = Path(args.work) / f"order_er21_lio_racy_t{threads}.npz"
        d = tf_run(a, "train", path, CASES["er21_lio"], iters=args.order_iters)
        for order in ("clean", "cost_first", "inc_first", "lost_cost", "lost_inc"):
            ours = Ours(CASES["er21_lio"], "matched", torch.float32, api="local")
            rows = []
            for it in range(args.order_iters):
                if it == 0:
                    ours.load(ref_params(d, "theta_main", "init_"), ref_params(d, "eta", "init_"))
                else:
                    ours.load(
                        ref_params(d, "theta_main", "after_", it - 1), ref_params(d, "eta", "after_", it - 1)
                    )
                _ordered_step(
                    ours,
                    make_td(d, it, False, torch.float32),
                    make_td(d, it, True, torch.float32),
                    float(d["eps"][it]),
                    order,
                )
                rows.append(max_diffs(ours.params()[1], ref_params(d, "eta", "after_", it)))
            worst = [max(r[l] for r in rows) for l in range(5)]
            res[f"threads={threads or 'default'}/{order}"] = {"iter1": rows[0], "worst": worst}
            print(
                f"  threads={threads or 'default':7} {order:10s} it1 η [{fmt(rows[0])}]  worst of {args.order_iters} [{fmt(worst)}]"
            )
    report["race_order"] = res


def check_race_bias(args, report):
    """Is the racy step's deviation from the clean step systematic? Over a long racy run of the
    reference (ER(2,1)), from the reference's state before every iteration: the clean incentive
    step Δ_inc and cost step Δ_cost (ours, local TF-Adam), and D = racy η - (η + Δ_inc + Δ_cost).
    Reports the mean projections <D, Δ>/|Δ|² (a lost or doubled step shows as -1 / +1) and |D|/|Δ|."""
    print("== race: bias of the racy step against the clean one", flush=True)
    res = {}
    for name in args.lockstep_cases:
        if CASES[name]["n"] != 2:
            continue
        path = Path(args.work) / f"lock_{name}_racy_t{args.ref_threads}_{args.iters}.npz"
        a = argparse.Namespace(**{**vars(args), "ref_step": "racy"})
        d = dict(np.load(path)) if path.exists() else tf_run(a, "train", path, CASES[name], iters=args.iters)
        ours = Ours(CASES[name], "matched", torch.float32, api="local")
        proj_inc, proj_cost, rel = [], [], []
        eta = ours.inc.parameter_list()
        for it in range(args.iters):
            pre = "init_" if it == 0 else "after_"
            ours.load(
                ref_params(d, "theta_main", pre, None if it == 0 else it - 1),
                ref_params(d, "eta", pre, None if it == 0 else it - 1),
            )
            tau, tau_hat = make_td(d, it, False, torch.float32), make_td(d, it, True, torch.float32)
            ours.pol.epsilon.fill_(float(d["eps"][it]))
            la = ours.loss.lookahead(tau)
            total = sum(outer_loss_i(ours.loss, la.model_params, tau_hat, i, 0.0) for i in range(2))
            gi = torch.autograd.grad(total, eta)
            inc = ours.loss.recompute_incentive(tau)
            gc = torch.autograd.grad(sum(cost_i(ours.loss, inc, tau, i, "sigmoid") for i in range(2)), eta)
            e0 = [p.detach().clone() for p in eta]
            ours.opt_inc.step(gi)
            e1 = [p.detach().clone() for p in eta]
            ours.opt_cost.step(gc)
            e2 = [p.detach().clone() for p in eta]
            racy = [torch.as_tensor(x).view_as(p) for x, p in zip(ref_params(d, "eta", "after_", it), eta)]
            flat = lambda xs: torch.cat([x.reshape(-1).double() for x in xs])  # noqa: E731
            di, dc = flat(e1) - flat(e0), flat(e2) - flat(e1)
            D = flat(racy) - flat(e2)
            proj_inc.append(float(D @ di / (di @ di)))
            proj_cost.append(float(D @ dc / (dc @ dc)))
            rel.append(float(D.norm() / (di + dc).norm()))
        pi, pc, r = np.array(proj_inc), np.array(proj_cost), np.array(rel)
        res[name] = {
            "proj_inc_mean": pi.mean(),
            "proj_inc_se": pi.std() / np.sqrt(len(pi)),
            "proj_cost_mean": pc.mean(),
            "proj_cost_se": pc.std() / np.sqrt(len(pc)),
            "rel_mean": r.mean(),
            "rel_max": r.max(),
            "rel_by_500": [float(r[i : i + 500].mean()) for i in range(0, len(r), 500)],
        }
        print(
            f"  {name}: <D,Δinc>/|Δinc|² {pi.mean():+.4f} ± {pi.std() / np.sqrt(len(pi)):.4f}, "
            f"<D,Δcost>/|Δcost|² {pc.mean():+.4f} ± {pc.std() / np.sqrt(len(pc)):.4f}, "
            f"|D|/|Δ| mean {r.mean():.3f} max {r.max():.3f} (by 500 its {[round(x, 3) for x in res[name]['rel_by_500']]})"
        )
    report["race_bias"] = res


def load_tf_adam(ours: Ours, d: dict) -> None:
    """The reference's Adam slots (dumped with ``--dump-from``) into the local TF-Adams of ``ours``
    (N = 2, own updates: one Adam over the stacked η whose agent-i slice is giver i's optimiser)."""
    for kind, opt in (("inc", ours.opt_inc), ("cost", ours.opt_cost)):
        for i in range(ours.n):
            for l in range(5):
                opt.m[l][0, i] = torch.as_tensor(d[f"adam_{kind}_m_{i}_{l}"])
                opt.v[l][0, i] = torch.as_tensor(d[f"adam_{kind}_v_{i}_{l}"])
        assert all(d[f"adam_{kind}_b2p_{i}"] == d[f"adam_{kind}_b2p_0"] for i in range(ours.n))
        opt.b1p, opt.b2p = np.float32(d[f"adam_{kind}_b1p_0"]), np.float32(d[f"adam_{kind}_b2p_0"])


def check_late(args, report):
    """Lockstep on a late segment: the reference trains ``--late-from`` iterations unrecorded, then
    ``--late-iters`` recorded; ours starts from its θ, η and Adam slots there (ER(2,1), local API)."""
    print(f"== late lockstep: iterations {args.late_from}..{args.late_from + args.late_iters}", flush=True)
    res = {}
    for name in args.lockstep_cases:
        if CASES[name]["n"] != 2:
            continue
        path = Path(args.work) / f"late_{name}_{args.ref_step}_{args.late_from}_{args.late_iters}.npz"
        d = (
            dict(np.load(path))
            if path.exists()
            else tf_run(
                args,
                "train",
                path,
                CASES[name],
                iters=args.late_from + args.late_iters,
                dump_from=args.late_from,
            )
        )
        for reset in (False, True):
            ours = Ours(CASES[name], "matched", torch.float32, api="local")
            ours.load(ref_params(d, "theta_main", "init_"), ref_params(d, "eta", "init_"))
            load_tf_adam(ours, d)
            rows = []
            for it in range(args.late_iters):
                if reset and it > 0:
                    ours.load(
                        ref_params(d, "theta_main", "after_", it - 1), ref_params(d, "eta", "after_", it - 1)
                    )
                ours.iterate(
                    make_td(d, it, False, torch.float32),
                    make_td(d, it, True, torch.float32),
                    float(d["eps"][it]),
                )
                th, eta = ours.params()
                rows.append(
                    (
                        max_diffs(th, ref_params(d, "theta_main", "after_", it)),
                        max_diffs(eta, ref_params(d, "eta", "after_", it)),
                    )
                )
            tag = f"{name}/{'reset' if reset else 'free'}"
            res[tag] = rows
            print(f"  {tag} (ε {float(d['eps'][0]):.3f})")
            for it in [*list(range(0, args.late_iters, args.print_every)), args.late_iters - 1]:
                dt, de = rows[it]
                print(f"    it {args.late_from + it + 1:6d}  θ [{fmt(dt)}]  η [{fmt(de)}]")
        # what the policies are doing there (from the reference's data): success of τ and τ̂
        succ = float(np.mean([d["done"][i][d["t"][i] - 1] == 1 for i in range(len(d["t"]))]))
        res[f"{name}/tau_success"] = succ
        print(f"  {name}: success of the recorded τ in the segment {succ:.2f}")
    report["late"] = res


def check_rollout(args, report):
    print("== rollout behaviour", flush=True)
    res = {}
    for name in ("er21_lio", "er21_pc", "er42_lio"):
        case = CASES[name]
        d = tf_run(args, "train", Path(args.work) / f"roll_{name}.npz", case, iters=args.rollout_iters)
        k = len(d["eps"]) - 1
        # probe: the parameters after iteration k-1 (θ, η) and θ̂ of iteration k; observations of all dumps
        obs, action = [], []
        for it in range(len(d["eps"])):
            for hat in (False, True):
                o, a, _, _, _ = to_ref_arrays(d, it, hat)
                obs.append(o)
                action.append(a)
        obs, action = np.concatenate(obs), np.concatenate(action)
        probe = {"obs": obs, "action": action, "eps": np.array(d["eps"][k])}
        theta = ref_params(d, "theta_main", "after_", k - 1)
        eta = ref_params(d, "eta", "after_", k - 1)
        theta_hat = ref_params(d, "theta_prime", "after_hat_", k)
        for l in range(6):
            probe[f"theta_main_{l}"], probe[f"theta_prime_{l}"] = theta[l], theta_hat[l]
        for l in range(5):
            probe[f"eta_{l}"] = eta[l]
        pin = Path(args.work) / f"probe_in_{name}.npz"
        np.savez(pin, **probe)
        p = tf_run(args, "probe", Path(args.work) / f"probe_{name}.npz", case, probe_in=pin)
        core, pol, inc = build_nets(case["n"], case["m"], torch.float32)
        set_params(pol, theta)
        set_params(inc, eta)
        o = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)  # [S=1, R, N, obs]
        a = torch.as_tensor(action, dtype=torch.int64).unsqueeze(0)
        hat = [torch.as_tensor(x).view_as(q) for x, q in zip(theta_hat, pol.parameter_list())]
        r = {}
        for e_name, e in (("train", float(d["eps"][k])), ("eval", 0.0)):
            ours_main = pol.prepared(None, e)(o)[0].double().numpy()
            ours_prime = pol.prepared(hat, e)(o)[0].double().numpy()
            r[f"probs_main_{e_name}"] = float(np.max(np.abs(ours_main - p[f"probs_main_{e_name}"])))
            r[f"probs_prime_{e_name}"] = float(np.max(np.abs(ours_prime - p[f"probs_prime_{e_name}"])))
        give = inc.prepared()(o, a)[0].double().numpy()
        r["give"] = float(np.max(np.abs(give - p["give"])))
        r["give_vs_functional"] = float(
            np.max(
                np.abs(inc.functional(inc.parameter_list(), o, a)[0].detach().double().numpy() - p["give"])
            )
        )
        r["reward_function_sigmoid"] = float(
            np.max(np.abs(give / R_MAX - p["reward_function"] * (1 - np.eye(case["n"]))))
        )
        r["recorded_given_vs_ours"] = None
        # env replay: the reference's joint actions and recorded incentives through our core
        env_obs = env_rew = 0.0
        mism_len = mism_term = 0
        given_diff = 0.0
        for it in range(len(d["eps"])):
            for hat_ in (False, True):
                ob, ac, rw, gv, t = to_ref_arrays(d, it, hat_)
                state = core.reset(None, None, torch.device("cpu"), None, torch.Size([1]))
                ended_at = None
                for s in range(t):
                    our_obs = core.observe(state)[0].double().numpy()
                    env_obs = max(env_obs, float(np.max(np.abs(our_obs - ob[s]))))
                    state, out = core.step(
                        state,
                        torch.as_tensor(ac[s]).view(1, -1),
                        torch.as_tensor(gv[s], dtype=torch.float32).view(1, case["n"], case["n"]),
                    )
                    env_rew = max(env_rew, float(np.max(np.abs(out.reward[0].double().numpy() - rw[s]))))
                    if bool(out.terminated[0]) and ended_at is None:
                        ended_at = s + 1
                dn = int(d["done_hat" if hat_ else "done"][it][t - 1])
                ref_term = dn == 1
                if (ended_at is not None) != ref_term:
                    mism_term += 1
                if ended_at is not None and ended_at != t:
                    mism_len += 1
                # the incentives the reference recorded vs ours recomputed at the same (obs, action)
                if it > 0 or hat_:
                    pass
        # the recorded incentives of the last iteration's τ were given with η after it k-1
        ob, ac, _, gv, t = to_ref_arrays(d, k, False)
        rec = (
            inc.prepared()(
                torch.as_tensor(ob, dtype=torch.float32).unsqueeze(0), torch.as_tensor(ac).unsqueeze(0)
            )[0]
            .double()
            .numpy()
        )
        given_diff = float(np.max(np.abs(rec - gv)))
        r["recorded_given_vs_ours"] = given_diff
        r["env_obs"], r["env_reward"], r["termination_mismatch"], r["length_mismatch"] = (
            env_obs,
            env_rew,
            mism_term,
            mism_len,
        )
        res[name] = r
        print(
            f"  {name}: "
            + ", ".join(f"{k2} {v:.1e}" if isinstance(v, float) else f"{k2} {v}" for k2, v in r.items())
        )
    # sampling statistics: fixed parameters (the reference's init), first joint action and length
    res["sampling"] = sampling_stats(args)
    # a two-sided z score of every length bin against the exact distribution
    for k, v in res["sampling"].items():
        for who in ("ref", "ours"):
            p_hat, p, m = np.array(v[f"length_hist_{who}"]), np.array(v["length_hist_exact"]), v[f"n_{who}"]
            v[f"length_z_{who}"] = ((p_hat - p) / np.sqrt(p * (1 - p) / m + 1e-12)).round(2).tolist()
        print(f"  sampling {k}: length z vs exact  ref {v['length_z_ref']}  ours {v['length_z_ours']}")
    report["rollout"] = res


@torch.no_grad()
def exact_episode_distribution(core, pol, inc, eps: float):
    """Exact distribution of the episode length and of success, by enumerating every joint action
    history of the room (ER(2,1): at most 9^5 histories) under π_ε and the incentives of η."""
    n = core.n_agents
    joint = torch.cartesian_prod(*[torch.arange(3)] * n).view(-1, n)  # [A^N, N]
    state = core.reset(None, None, torch.device("cpu"), None, torch.Size([1, 1]))
    weight = torch.ones(1, 1, dtype=torch.float64)
    lengths = np.zeros(core.max_steps + 1)
    success = 0.0
    for t in range(core.max_steps):
        obs = core.observe(state)  # [1, H, N, obs]
        probs = pol.prepared(None, eps)(obs).double()  # [1, H, N, A]
        h = obs.shape[1]
        pj = torch.ones(1, h, joint.shape[0], dtype=torch.float64)
        for i in range(n):
            pj = pj * probs[:, :, i, :][:, :, joint[:, i]]
        w = (weight.unsqueeze(-1) * pj).view(1, -1)

        def rep(x, h=h):  # every history repeated for every joint action
            return (
                x.unsqueeze(2)
                .expand(x.shape[0], h, joint.shape[0], *x.shape[2:])
                .reshape(1, -1, *x.shape[2:])
            )

        st = {k: rep(v) for k, v in state.items()}
        act = joint.unsqueeze(0).expand(h, *joint.shape).reshape(1, -1, n)
        gift = inc.prepared()(rep(obs), act)
        st, out = core.step(st, act, gift)
        term = out.terminated.view(1, -1)
        lengths[t + 1] += float(w[term].sum())
        success += float(w[term].sum())
        keep = ~term[0]
        if t == core.max_steps - 1:
            lengths[t + 1] += float(w[0, keep].sum())
            break
        state = {k: v[:, keep] for k, v in st.items()}
        weight = w[:, keep]
    return lengths[1:], success


def sampling_stats(args):
    from pimbot_rl.trainers.rng import SeedStreams
    from pimbot_rl.trainers.rollout import rollout

    out = {}
    case = CASES["er21_lio"]
    d = np.load(Path(args.work) / "roll_er21_lio.npz")
    k = len(d["eps"]) - 1
    init = {}
    for g in ("theta_main", "eta"):
        for l, x in enumerate(ref_params(d, g, "after_", k)):
            init[f"{g}_{l}"] = x
    pin = Path(args.work) / "sample_init.npz"
    np.savez(pin, **init)
    for eps in (0.5, 0.1):
        a = argparse.Namespace(**{**vars(args), "seed": args.seed + int(eps * 100)})  # independent TF streams
        s = tf_run(
            a,
            "sample",
            Path(args.work) / f"sample_{eps}.npz",
            case,
            init_in=pin,
            episodes=args.sample_episodes,
            eps=eps,
        )
        core, pol, inc = build_nets(case["n"], case["m"], torch.float32)
        set_params(pol, ref_params(d, "theta_main", "after_", k))
        set_params(inc, ref_params(d, "eta", "after_", k))
        td = rollout(
            core,
            pol,
            inc,
            (1, args.sample_episodes * 10),
            SeedStreams([args.seed + int(eps * 100)]),
            epsilon=eps,
        )
        valid = td["valid"][0]
        lengths = valid.sum(-1).numpy()
        first = td["agents", "action"][0, :, 0].numpy()
        ref_first = s["first_action"]
        cats = [(a, b) for a in range(3) for b in range(3)]
        fr = np.array([np.mean((ref_first[:, 0] == a) & (ref_first[:, 1] == b)) for a, b in cats])
        fo = np.array([np.mean((first[:, 0] == a) & (first[:, 1] == b)) for a, b in cats])
        # the exact first-step joint distribution from the probabilities
        o0 = core.observe(core.reset(None, None, torch.device("cpu"), None, torch.Size([1])))
        p0 = pol.prepared(None, eps)(o0)[0].double().numpy()
        fe = np.array([p0[0, a] * p0[1, b] for a, b in cats])
        exact_len, exact_succ = exact_episode_distribution(core, pol, inc, eps)
        lr_hist = np.bincount(s["length"], minlength=6)[1:] / len(s["length"])
        lo_hist = np.bincount(lengths, minlength=6)[1:] / len(lengths)
        out[f"eps={eps}"] = {
            "first_joint_ref": fr.round(4).tolist(),
            "first_joint_ours": fo.round(4).tolist(),
            "first_joint_exact": fe.round(4).tolist(),
            "length_hist_ref": lr_hist.round(4).tolist(),
            "length_hist_ours": lo_hist.round(4).tolist(),
            "length_hist_exact": exact_len.round(4).tolist(),
            "success_exact": round(exact_succ, 4),
            "success_ref": float(np.mean(s["success"])),
            "success_ours": float(td["next", "terminated"][0].any(-2).float().mean()),
            "n_ref": len(s["length"]),
            "n_ours": int(lengths.shape[0]),
        }
        print(f"  sampling eps={eps}: " + json.dumps(out[f"eps={eps}"]))
    return out


def trainer_lockstep(args, case_name: str, d: dict, algorithm: dict, reset: bool = False):
    """``Trainer.iteration`` itself, its two rollouts replaced by the reference's τ and τ̂."""
    import tempfile

    from pimbot_rl.config.schema import AlgorithmConfig, EnvConfig, TrainConfig
    from pimbot_rl.trainers import Trainer

    case = CASES[case_name]
    cfg = TrainConfig(
        env=EnvConfig(name=f"er_{case['n']}_{case['m']}", n_agents=case["n"], min_at_lever=case["m"]),
        algorithm=AlgorithmConfig(**algorithm),
        manipulation={"name": "partial_communication"} if case["greedy"] else {"name": "none"},
        run_dir=tempfile.mkdtemp(prefix="refdiff_"),
        progress=False,
        logger=[],
    )
    tr = Trainer(cfg)
    set_params(tr.policy, ref_params(d, "theta_main", "init_"))
    set_params(tr.incentive, ref_params(d, "eta", "init_"))
    queue = []

    def fake_rollout(batch, streams, epsilon, params=None, act_transforms=None, training=False):
        td = queue.pop(0)
        if params is not None:  # τ̂: the θ̂ the trainer would act with must be the reference's
            hat = [np.asarray(x) for x in as_np(params)]
            fake_rollout.hat.append(
                max_diffs(hat, ref_params(d, "theta_prime", "after_hat_", fake_rollout.it))
            )
        return td

    fake_rollout.hat = []
    tr._rollout = fake_rollout
    rows = []
    for it in range(len(d["eps"])):
        if reset and it > 0:
            set_params(tr.policy, ref_params(d, "theta_main", "after_", it - 1))
            set_params(tr.incentive, ref_params(d, "eta", "after_", it - 1))
        tr.episode = it * cfg.episodes_per_iter
        fake_rollout.it = it
        queue[:] = [make_td(d, it, False, torch.float32), make_td(d, it, True, torch.float32)]
        assert abs(tr.epsilon() - float(d["eps"][it])) < 1e-6
        tr.iteration()
        th, eta = as_np(tr.policy.parameter_list()), as_np(tr.incentive.parameter_list())
        rows.append(
            (
                max_diffs(th, ref_params(d, "theta_main", "after_", it)),
                max_diffs(eta, ref_params(d, "eta", "after_", it)),
                fake_rollout.hat[-1],
            )
        )
    return rows


def stack_tds(tds: list[TensorDict]) -> TensorDict:
    """Per-seed ``[1, 1, T_s, ...]`` tensordicts -> one ``[S, 1, max T, ...]`` (padding invalid)."""
    t_max = max(td.shape[2] for td in tds)
    out = []
    for td in tds:
        pad = t_max - td.shape[2]
        if pad:
            td = torch.cat([td, td[:, :, -1:].clone().expand(1, 1, pad).clone()], dim=2)
            td["valid"][:, :, -pad:] = False
        out.append(td)
    return torch.cat(out, dim=0)


def trainer_vector_lockstep(args, dumps: list[dict], algorithm: dict, n: int = 2, m: int = 1):
    """``Trainer.iteration`` with S vectorised seeds, seed s replaying reference run s."""
    import tempfile

    from pimbot_rl.config.schema import AlgorithmConfig, EnvConfig, TrainConfig
    from pimbot_rl.trainers import Trainer

    S = len(dumps)
    cfg = TrainConfig(
        env=EnvConfig(name=f"er_{n}_{m}", n_agents=n, min_at_lever=m),
        algorithm=AlgorithmConfig(**algorithm),
        seeds=list(range(S)),
        run_dir=tempfile.mkdtemp(prefix="refdiff_"),
        progress=False,
        logger=[],
    )
    tr = Trainer(cfg)
    with torch.no_grad():
        for net, group in ((tr.policy, "theta_main"), (tr.incentive, "eta")):
            for l, p in enumerate(net.parameter_list()):
                for s_, d in enumerate(dumps):
                    p[s_] = torch.as_tensor(ref_params(d, group, "init_")[l])
    queue = []
    tr._rollout = lambda *a, **k: queue.pop(0)
    k = min(len(d["eps"]) for d in dumps)
    rows = []
    for it in range(k):
        tr.episode = it
        queue[:] = [
            stack_tds([make_td(d, it, False, torch.float32) for d in dumps]),
            stack_tds([make_td(d, it, True, torch.float32) for d in dumps]),
        ]
        tr.iteration()
        per_seed = []
        for s_, d in enumerate(dumps):
            th = [p[s_].detach().double().numpy() for p in tr.policy.parameter_list()]
            eta = [p[s_].detach().double().numpy() for p in tr.incentive.parameter_list()]
            per_seed.append(
                (
                    max(max_diffs(th, ref_params(d, "theta_main", "after_", it))),
                    max(max_diffs(eta, ref_params(d, "eta", "after_", it))),
                )
            )
        rows.append(per_seed)
    return rows


def check_vector(args, report):
    """Vectorised seeds: 3 seeds in one Trainer, each replaying its own reference run."""
    print("== vectorised seeds (3 reference runs in one Trainer)", flush=True)
    dumps = []
    for seed in (args.seed, args.seed + 1, args.seed + 2):
        a = argparse.Namespace(**{**vars(args), "seed": seed})
        path = Path(args.work) / f"vec_er21_lio_{seed}_{args.vector_iters}.npz"
        dumps.append(
            dict(np.load(path))
            if path.exists()
            else tf_run(a, "train", path, CASES["er21_lio"], iters=args.vector_iters)
        )
    res = {}
    for label, algo in (("lio_reference", REFERENCE_ALGO),):
        rows = trainer_vector_lockstep(args, dumps, algo)
        res[label] = rows
        for it in [*list(range(0, len(rows), args.print_every)), len(rows) - 1]:
            print(
                f"  {label} it {it + 1:4d}  "
                + "  ".join(f"seed{s_}: θ {dt:.1e} η {de:.1e}" for s_, (dt, de) in enumerate(rows[it]))
            )
    report["vector"] = res


def check_e2e(args, report):
    """Our whole Trainer (its own rollouts) from the reference run's initial weights, S seeds that
    differ only in their sampling streams: evaluation success over training, to set against the
    reference run's own state at the same iteration (the ``late`` dump)."""
    import tempfile

    import pandas as pd

    from pimbot_rl.config.schema import AlgorithmConfig, EnvConfig, TrainConfig
    from pimbot_rl.trainers import Trainer

    print(
        f"== end to end: our Trainer from the reference's init, {args.e2e_seeds} sampling seeds, "
        f"{args.e2e_episodes} episodes",
        flush=True,
    )
    res = {}
    for name in args.lockstep_cases:
        case = CASES[name]
        path = Path(args.work) / f"one_{name}.npz"
        d = dict(np.load(path)) if path.exists() else tf_run(args, "train", path, case, iters=1)
        cfg = TrainConfig(
            env=EnvConfig(name=f"er_{case['n']}_{case['m']}", n_agents=case["n"], min_at_lever=case["m"]),
            algorithm=AlgorithmConfig(**REFERENCE_ALGO),
            manipulation={"name": "partial_communication"} if case["greedy"] else {"name": "none"},
            seeds=[1000 + i for i in range(args.e2e_seeds)],
            episodes=args.e2e_episodes,
            eval_every=args.e2e_eval_every,
            n_eval=10,
            run_dir=tempfile.mkdtemp(prefix="refdiff_e2e_"),
            progress=False,
            logger=[],
            checkpoint_every=10**9,
        )
        tr = Trainer(cfg)
        with torch.no_grad():
            for net, group in ((tr.policy, "theta_main"), (tr.incentive, "eta")):
                for l, p in enumerate(net.parameter_list()):
                    p.copy_(torch.as_tensor(ref_params(d, group, "init_")[l]).expand_as(p))
        t0 = time.perf_counter()
        tr.train()
        df = pd.read_csv(Path(cfg.run_dir) / "eval.csv")
        curve = df.groupby("episode")[["success_rate", "collective_return"]].mean()
        res[name] = {
            "curve": curve.reset_index().values.tolist(),
            "per_seed_final": df[df.episode == df.episode.max()].success_rate.tolist(),
        }
        print(
            f"  {name} ({time.perf_counter() - t0:.0f}s): mean eval success by episode "
            + " ".join(f"{int(e)}:{r:.2f}" for e, r in zip(curve.index, curve.success_rate))
        )
        print(f"    final success per seed {res[name]['per_seed_final']}")
    report["e2e"] = res


def _train_from(case: dict, inits: list[dict] | None, seeds: list[int], episodes: int, eval_every: int):
    """Our Trainer (algorithm=lio_reference) on ``seeds``; seed s starts from ``inits[s]`` (a
    reference dump) or, with ``inits=None``, from our own initialisation. Returns eval.csv."""
    import tempfile

    import pandas as pd

    from pimbot_rl.config.schema import AlgorithmConfig, EnvConfig, TrainConfig
    from pimbot_rl.trainers import Trainer

    cfg = TrainConfig(
        env=EnvConfig(name=f"er_{case['n']}_{case['m']}", n_agents=case["n"], min_at_lever=case["m"]),
        algorithm=AlgorithmConfig(**REFERENCE_ALGO),
        manipulation={"name": "partial_communication"} if case["greedy"] else {"name": "none"},
        seeds=seeds,
        episodes=episodes,
        eval_every=eval_every,
        n_eval=10,
        run_dir=tempfile.mkdtemp(prefix="refdiff_init_"),
        progress=False,
        logger=[],
        checkpoint_every=10**9,
    )
    tr = Trainer(cfg)
    if inits is not None:
        with torch.no_grad():
            for net, group in ((tr.policy, "theta_main"), (tr.incentive, "eta")):
                for l, p in enumerate(net.parameter_list()):
                    for s_, d in enumerate(inits):
                        p[s_] = torch.as_tensor(ref_params(d, group, "init_")[l])
    tr.train()
    return pd.read_csv(Path(cfg.run_dir) / "eval.csv")


def check_init(args, report):
    """Reference initialisations vs ours, everything else ours: does PC converge sooner than LIO?"""
    from pimbot_rl.experiments.convergence import convergence_by_seed

    print(
        f"== initial weights: {args.init_seeds} reference inits vs {args.init_seeds} of ours, "
        f"{args.init_episodes} episodes, our Trainer (lio_reference)",
        flush=True,
    )
    inits = []
    for k in range(args.init_seeds):
        seed = args.seed + k
        a = argparse.Namespace(**{**vars(args), "seed": seed})
        path = Path(args.work) / f"init_er21_{seed}.npz"
        inits.append(
            dict(np.load(path)) if path.exists() else tf_run(a, "train", path, CASES["er21_lio"], iters=1)
        )
    res = {}
    seeds = list(range(args.init_seeds))
    for init_name, init in (("reference", inits), ("ours", None)):
        for name in ("er21_lio", "er21_pc"):
            t0 = time.perf_counter()
            df = _train_from(CASES[name], init, seeds, args.init_episodes, 100)
            conv = convergence_by_seed(df, 9.0)
            succ = df.groupby("episode").success_rate.mean()
            blocks = [
                float(succ[(succ.index > b) & (succ.index <= b + 2000)].mean())
                for b in range(0, args.init_episodes, 2000)
            ]
            res[f"{init_name}/{name}"] = {"convergence": conv, "success_by_2000": blocks}
            cv = list(conv.values())
            print(
                f"  init={init_name:9s} {name}: convergence per seed {cv}  "
                f"mean eval success per 2000 episodes {[round(b, 2) for b in blocks]}  ({time.perf_counter() - t0:.0f}s)",
                flush=True,
            )
    report["init"] = res


def _replica_summary(res: dict, big: int) -> dict:
    """Over all (init, replica) runs: converged counts, medians (not converged = ``big``), and how
    often PC is sooner than LIO for the same init and replica index."""
    lio = [c for v in res["er21_lio"].values() for c in v]
    pc = [c for v in res["er21_pc"].values() for c in v]
    fill = lambda xs: np.array([big if c is None else c for c in xs], dtype=float)  # noqa: E731
    lo, po = fill(lio), fill(pc)
    return {
        "n": len(lio),
        "lio_converged": int(sum(c is not None for c in lio)),
        "pc_converged": int(sum(c is not None for c in pc)),
        "lio_median": float(np.median(lo)),
        "pc_median": float(np.median(po)),
        "pc_sooner": int(np.sum(po < lo)),
        "ratio_of_medians": float(np.median(lo) / np.median(po)),
    }


def check_replicas(args, report):
    """The reference's own initialisations (seeds 12341.., its runs er1..), R sampling replicas
    each, our Trainer: convergence of LIO and PC per init (compare the reference's own runs)."""
    from pimbot_rl.experiments.convergence import convergence_by_seed

    n_init, reps = args.replica_inits, args.replicas
    print(
        f"== {n_init} {args.replica_source} inits x {reps} sampling replicas, {args.replica_episodes} episodes",
        flush=True,
    )
    inits = []
    for k in range(n_init):
        seed = args.seed + k
        if args.replica_source == "ours":  # our own initialisation of seed k, in the dump layout
            g = torch.Generator().manual_seed(args.replica_offset + k)
            obs_dim = EscapeRoomCore(2, 1).obs_dim
            pol = PolicyNet(obs_dim, 3, 2, (64, 32), (1,), generators=[g])
            inc = IncentiveNet(obs_dim, 3, 2, (64, 16), R_MAX, (1,), generators=[g])
            d = {f"init_theta_main_{l}": x for l, x in enumerate(as_np(pol.parameter_list()))}
            d.update({f"init_eta_{l}": x for l, x in enumerate(as_np(inc.parameter_list()))})
            inits.append(d)
            continue
        a = argparse.Namespace(**{**vars(args), "seed": seed})
        path = Path(args.work) / f"init_er21_{seed}.npz"
        inits.append(
            dict(np.load(path)) if path.exists() else tf_run(a, "train", path, CASES["er21_lio"], iters=1)
        )
    if args.replica_source == "ours":
        print(
            f"  (our own initialisations of seeds {args.replica_offset}..{args.replica_offset + n_init - 1}, as the Trainer draws them)"
        )
    res = {}
    seeds = [100 * r + k for k in range(n_init) for r in range(reps)]
    per_seed_init = [inits[k] for k in range(n_init) for r in range(reps)]
    for name in ("er21_lio", "er21_pc"):
        t0 = time.perf_counter()
        df = _train_from(CASES[name], per_seed_init, seeds, args.replica_episodes, 100)
        conv = convergence_by_seed(df, 9.0)
        label = (
            (lambda k: f"ours{args.replica_offset + k}")
            if args.replica_source == "ours"
            else (lambda k: args.seed + k)
        )
        by_init = {label(k): [conv[100 * r + k] for r in range(reps)] for k in range(n_init)}
        res[name] = by_init
        print(f"  {name} ({time.perf_counter() - t0:.0f}s):", flush=True)
        for k, v in by_init.items():
            print(f"    init {k}: {v}")
    for k in res["er21_lio"]:
        big = args.replica_episodes + 1
        lio = [big if c is None else c for c in res["er21_lio"][k]]
        pc = [big if c is None else c for c in res["er21_pc"][k]]
        print(
            f"  init {k}: median LIO {np.median(lio):.0f}  PC {np.median(pc):.0f}  (not converged counted as {big})"
        )
    res["summary"] = _replica_summary(res, args.replica_episodes + 1)
    print("  summary: " + json.dumps(res["summary"]))
    report["replicas"] = res


REFERENCE_ALGO = {
    "incentive_update": "coupled",
    "lookahead_mode": "auto",
    "outer_epsilon": 0.0,
    "adam_eps_style": "tf",
    "cost_units": "sigmoid",
}


def check_trainer(args, report):
    print(f"== Trainer.iteration on the reference's trajectories ({args.iters} iterations)", flush=True)
    res = {}
    for name in args.lockstep_cases:
        path = Path(args.work) / f"lock_{name}_{args.ref_step}_t{args.ref_threads}_{args.iters}.npz"
        d = (
            dict(np.load(path))
            if path.exists()
            else tf_run(args, "train", path, CASES[name], iters=args.iters)
        )
        for label, algo in (("lio_reference", REFERENCE_ALGO), ("lio", {})):
            if label not in args.trainer_algos.split(","):
                continue
            for reset in (False, True):
                rows = trainer_lockstep(args, name, d, algo, reset)
                tag = f"{label}/{'reset' if reset else 'free'}"
                res[f"{name}/{tag}"] = rows
                print(f"  {name} algorithm={tag}")
                for it in [*list(range(0, args.iters, args.print_every)), args.iters - 1]:
                    dt, de, dh = rows[it]
                    print(f"    it {it + 1:4d}  θ [{fmt(dt)}]  η [{fmt(de)}]  θ̂ acting max {max(dh):.1e}")
    report["trainer"] = res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference", required=True, help="checkout of the PIMbot fork of the LIO code")
    ap.add_argument("--tf-python", required=True, help="python of a venv with tensorflow (tf.compat.v1)")
    ap.add_argument("--work", default="/tmp/reference_diff", help="where the .npz exchange files go")
    ap.add_argument("--checks", default="one,lockstep,trainer,rollout,race")
    ap.add_argument("--variants", default="asis,matched")
    ap.add_argument("--api", choices=("auto", "new", "local"), default="auto")
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--lockstep-cases", default="er21_lio,er21_pc")
    ap.add_argument("--rollout-iters", type=int, default=30)
    ap.add_argument("--race-warmup", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--sample-episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=12341)
    ap.add_argument(
        "--ref-step",
        choices=("clean", "racy"),
        default="clean",
        help="the reference's incentive step in train runs (racy: its own combined sess.run)",
    )
    ap.add_argument("--ref-threads", type=int, default=1, help="TF threads of train runs (0: TF default)")
    ap.add_argument("--trainer-algos", default="lio_reference,lio")
    ap.add_argument("--print-every", type=int, default=20)
    ap.add_argument("--order-iters", type=int, default=20)
    ap.add_argument("--late-from", type=int, default=8000)
    ap.add_argument("--vector-iters", type=int, default=100)
    ap.add_argument("--e2e-seeds", type=int, default=8)
    ap.add_argument("--init-seeds", type=int, default=8)
    ap.add_argument("--replica-inits", type=int, default=5)
    ap.add_argument("--replicas", type=int, default=4)
    ap.add_argument("--replica-source", choices=("reference", "ours"), default="reference")
    ap.add_argument("--replica-offset", type=int, default=0, help="first seed of our own initialisations")
    ap.add_argument("--replica-episodes", type=int, default=20000)
    ap.add_argument("--init-episodes", type=int, default=12000)
    ap.add_argument("--e2e-episodes", type=int, default=8200)
    ap.add_argument("--e2e-eval-every", type=int, default=400)
    ap.add_argument("--late-iters", type=int, default=200)
    ap.add_argument("--report", default="", help="write the numbers as JSON here")
    args = ap.parse_args()
    args.variants = args.variants.split(",")
    args.lockstep_cases = args.lockstep_cases.split(",")
    Path(args.work).mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    report = {}
    checks = args.checks.split(",")
    for name, fn in (
        ("one", check_one),
        ("lockstep", check_lockstep),
        ("trainer", check_trainer),
        ("rollout", check_rollout),
        ("race", check_race),
        ("race_order", check_race_order),
        ("race_bias", check_race_bias),
        ("late", check_late),
        ("vector", check_vector),
        ("e2e", check_e2e),
        ("init", check_init),
        ("replicas", check_replicas),
    ):
        if name in checks:
            fn(args, report)
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
