"""TF half of ``reference_diff.py``: drives the authors' TF1 LIO / PIMbot code and dumps what it does.

Run with a python that has TensorFlow (``tensorflow-cpu==2.15.1``, ``numpy<2``); it never imports
torch or pimbot_rl. It imports the reference from ``--reference`` (a checkout of the PIMbot fork
of 011235813/lio) and uses its own ``run_episode``, agents, env and update methods; this file
only builds the agents the way its training script does, seeds TensorFlow/numpy, and records.

Modes:
    ``train``   run ``--iters`` iterations of the reference's training loop and dump, per
                iteration, τ and τ̂ (all agents' buffers), θ̂ (after the policy step), θ and η
                after the iteration, and the incentive/cost gradients of every giver.
    ``race``    from one state, run the reference's combined ``sess.run([reward_op, cost_op])``
                ``--repeats`` times (state restored in between) and report the spread of η.
    ``probe``   for the parameters and observations in ``--probe-in`` (written by the torch
                side), the reference's action probabilities (ε and ε = 0, θ and θ̂ networks)
                and ``give_reward`` outputs.
    ``sample``  ``--episodes`` rollouts with fixed parameters (no learning): the statistics
                of the reference's own sampling.

The incentive step: ``--step clean`` (default) computes each giver's incentive gradient and cost
gradient at the same η (two fetches in one ``sess.run`` with no update), then applies them with
the same Adam objects in two separate ``sess.run`` calls; ``--step racy`` runs the reference's
own ``sess.run([reward_op, cost_op])``.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import types

import numpy as np


def _shim(reference: str) -> None:
    import tensorflow.compat.v1 as tf1

    tf1.disable_v2_behavior()
    tf1.logging.set_verbosity(tf1.logging.ERROR)
    sys.modules["tensorflow"] = tf1
    # modules the reference imports but this driver never uses
    for name in ("scipy", "scipy.stats", "lola", "lola.envs", "lola.envs.prisoners_dilemma"):
        if name not in sys.modules:
            try:
                __import__(name)
            except ImportError:
                sys.modules[name] = types.ModuleType(name)
    sys.modules["scipy"].stats = sys.modules["scipy.stats"]
    pd = sys.modules["lola.envs.prisoners_dilemma"]
    if not hasattr(pd, "IteratedPrisonersDilemma"):
        pd.IteratedPrisonersDilemma = object
    root = os.path.abspath(reference)
    sys.path.insert(0, root)
    # the reference's package __init__ files import everything (gym, social_dilemmas, ...):
    # register the packages bare so that only the submodules used here are imported
    for pkg in ("lio", "lio.alg", "lio.env", "lio.utils"):
        m = types.ModuleType(pkg)
        m.__path__ = [os.path.join(root, *pkg.split("."))]
        sys.modules[pkg] = m


# --------------------------------------------------------------------------- optimiser hook
_OPT = {}  # racy op -> recorder


def _install_adam_recorder(tf):
    base = tf.train.AdamOptimizer

    class RecordingAdam(base):
        """Adam whose ``minimize`` also builds a gradient fetch and a placeholder-fed apply op."""

        def minimize(self, loss, **kw):
            gv = [(g, v) for g, v in self.compute_gradients(loss) if g is not None]
            racy = self.apply_gradients(gv)
            self.rec_vars = [v for _, v in gv]
            self.rec_grads = [g for g, _ in gv]
            self.rec_ph = [tf.placeholder(v.dtype.base_dtype, v.shape) for v in self.rec_vars]
            self.rec_apply = self.apply_gradients(list(zip(self.rec_ph, self.rec_vars)))
            _OPT[racy] = self
            return racy

    tf.train.AdamOptimizer = RecordingAdam


class _Session:
    """Wraps the session handed to ``train_reward``: the clean incentive step and gradient logging."""

    def __init__(self, sess, step: str):
        self.sess, self.step, self.log = sess, step, []

    def run(self, fetches, feed_dict=None):
        if (
            isinstance(fetches, list)
            and fetches
            and all(f in _OPT for f in fetches if not isinstance(f, list))
        ):
            opts = [_OPT[f] for f in fetches]
            grads = self.sess.run([o.rec_grads for o in opts], feed_dict=feed_dict)
            self.log.append([(o, g) for o, g in zip(opts, grads)])
            if self.step == "racy":
                return self.sess.run(fetches, feed_dict=feed_dict)
            for o, g in zip(opts, grads):  # same η for both gradients, then one update after the other
                self.sess.run(o.rec_apply, feed_dict=dict(zip(o.rec_ph, g)))
            return None
        return self.sess.run(fetches, feed_dict=feed_dict)


# --------------------------------------------------------------------------- building
def build(args):
    import tensorflow as tf
    from lio.alg import config_room_lio, lio_agent, lio_agent_greedy
    from lio.env import room_symmetric

    np.random.seed(args.seed)
    random.seed(args.seed)
    tf.set_random_seed(args.seed)
    lio_agent_greedy.greedy = bool(args.greedy)
    lio_agent_greedy.periodic_no_action = 0  # the toggle bypass, on at the published commit
    lio_agent_greedy.asc_to_dec = False
    lio_agent_greedy.adversarial = 0
    lio_agent_greedy.no_acion = False
    lio_agent_greedy.random_action = False
    _install_adam_recorder(tf)

    config = config_room_lio.get_config()
    config.env.n_agents = args.n_agents
    config.env.min_at_lever = args.min_lever
    env = room_symmetric.Env(config.env)
    # as train_lio.train: agent 0 is the (possibly adversarial) greedy-module agent, the rest LIO
    agents = [
        lio_agent_greedy.LIO(
            config.lio,
            env.l_obs,
            env.l_action,
            config.nn,
            "agent_0",
            config.env.r_multiplier,
            env.n_agents,
            0,
        )
    ]
    for i in range(1, env.n_agents):
        agents.append(
            lio_agent.LIO(
                config.lio,
                env.l_obs,
                env.l_action,
                config.nn,
                f"agent_{i}",
                config.env.r_multiplier,
                env.n_agents,
                i,
            )
        )
    for a in agents:
        a.receive_list_of_agents(agents)
        a.create_policy_gradient_op()
        a.create_update_op()
    for a in agents:
        a.create_reward_train_op()
    threads = (
        {}
        if args.threads == 0
        else {"intra_op_parallelism_threads": args.threads, "inter_op_parallelism_threads": args.threads}
    )
    proto = tf.ConfigProto(**threads)
    proto.device_count["GPU"] = 0
    sess = tf.Session(config=proto)
    sess.run(tf.global_variables_initializer())
    return tf, config, env, agents, sess


def param_names(n_agents):
    pol = [
        "actor_h1/kernel",
        "actor_h1/bias",
        "actor_h2/kernel",
        "actor_h2/bias",
        "actor_out/kernel",
        "actor_out/bias",
    ]
    inc = ["reward_h1/kernel", "reward_h1/bias", "reward_h2/kernel", "reward_h2/bias", "reward/kernel"]
    return pol, inc


def variables(tf, n_agents):
    """{'theta_main': [[vars of agent i]], 'theta_prime': ..., 'eta': ...} in our layer order."""
    allv = {v.op.name: v for v in tf.global_variables()}
    pol, inc = param_names(n_agents)
    out = {"theta_main": [], "theta_prime": [], "eta": []}
    for i in range(n_agents):
        a = f"agent_{i}"
        out["theta_main"].append([allv[f"{a}/policy_main/policy/{n}"] for n in pol])
        out["theta_prime"].append([allv[f"{a}/policy_prime/policy/{n}"] for n in pol])
        out["eta"].append([allv[f"{a}/policy_main/eta/{n}"] for n in inc])
    return out


def read_params(sess, vs):
    """name -> array [N, ...] for every group and layer."""
    out = {}
    for group, per_agent in vs.items():
        vals = sess.run(per_agent)
        for l in range(len(per_agent[0])):
            out[f"{group}_{l}"] = np.stack([vals[i][l] for i in range(len(per_agent))])
    return out


def write_params(sess, vs, params, groups=("theta_main", "eta")):
    for group in groups:
        for i, per in enumerate(vs[group]):
            for l, v in enumerate(per):
                v.load(params[f"{group}_{l}"][i], sess)


def buffers_to_arrays(bufs, n):
    t = len(bufs[0].obs)
    obs = np.stack([np.stack(b.obs) for b in bufs], 1)  # [T, N, obs]
    action = np.stack([np.asarray(b.action) for b in bufs], 1)  # [T, N]
    reward = np.stack([np.asarray(b.reward) for b in bufs], 1)  # [T, N]
    given = np.stack(bufs[0].r_from_others)  # [T, N(giver), N]: every buffer holds the same matrix
    done = np.asarray(bufs[0].done)
    return t, obs, action, reward, given, done


def _pad(x, t_max):
    out = np.zeros((t_max, *x.shape[1:]), dtype=x.dtype)
    out[: x.shape[0]] = x
    return out


# --------------------------------------------------------------------------- modes
def mode_train(args):
    tf, config, env, agents, sess = build(args)
    from lio.alg import train_lio

    vs = variables(tf, args.n_agents)
    wrapped = _Session(sess, args.step)
    eps = config.lio.epsilon_start
    eps_step = (eps - config.lio.epsilon_end) / config.lio.epsilon_div
    if args.init_in:
        init = dict(np.load(args.init_in))
        write_params(sess, vs, init)
    init = read_params(sess, vs)
    adam0 = adam_state(sess, vs) if args.dump_from == 0 else None
    T = config.env.max_steps
    rec = {
        k: []
        for k in (
            "eps",
            "t",
            "obs",
            "action",
            "reward",
            "given",
            "done",
            "t_hat",
            "obs_hat",
            "action_hat",
            "reward_hat",
            "given_hat",
            "done_hat",
        )
    }
    params_log, grads_log = [], []
    for it in range(args.iters):
        if it == args.dump_from and it > 0:  # the state the dumped segment starts from
            init = read_params(sess, vs)
            adam0 = adam_state(sess, vs)
        bufs, _ = train_lio.run_episode(sess, env, agents, eps, prime=False)
        for a in agents:
            a.update(sess, bufs[a.agent_id], eps)
        bufs_new, _ = train_lio.run_episode(sess, env, agents, eps, prime=True)
        if it < args.dump_from:  # run the reference's iteration without recording it
            for a in agents:
                if a.can_give:
                    a.train_reward(wrapped, bufs, bufs_new, eps)
            wrapped.log = []
            for a in agents:
                a.update_main(sess)
            if eps > config.lio.epsilon_end:
                eps -= eps_step
            continue
        theta_hat = read_params(sess, {"theta_prime": vs["theta_prime"]})
        wrapped.log = []
        for a in agents:
            if a.can_give:
                a.train_reward(wrapped, bufs, bufs_new, eps)
        coupled_theta = read_params(sess, {"theta_main": vs["theta_main"]})  # before θ <- θ̂
        for a in agents:
            a.update_main(sess)
        after = read_params(sess, {"theta_main": vs["theta_main"], "eta": vs["eta"]})
        p = {
            **{"hat_" + k: v for k, v in theta_hat.items()},
            **after,
            **{"coupled_" + k: v for k, v in coupled_theta.items()},
        }
        params_log.append(p)
        # gradients of giver i: reward loss and cost w.r.t. every η (and θ, for the record)
        g = {}
        eta_set = {v.ref(): (i, l) for i, per in enumerate(vs["eta"]) for l, v in enumerate(per)}
        for gi, entry in enumerate(wrapped.log):
            for kind, (opt, vals) in zip(("inc", "cost"), entry):
                for v, val in zip(opt.rec_vars, vals):
                    key = eta_set.get(v.ref())
                    if key is not None:
                        g[f"g{kind}_giver{gi}_eta{key[0]}_{key[1]}"] = val
        grads_log.append(g)
        for suffix, b in (("", bufs), ("_hat", bufs_new)):
            t, obs, action, reward, given, done = buffers_to_arrays(b, args.n_agents)
            rec["t" + suffix].append(t)
            rec["obs" + suffix].append(_pad(obs, T))
            rec["action" + suffix].append(_pad(action, T))
            rec["reward" + suffix].append(_pad(reward, T))
            rec["given" + suffix].append(_pad(given, T))
            rec["done" + suffix].append(_pad(done, T))
        rec["eps"].append(eps)
        if eps > config.lio.epsilon_end:
            eps -= eps_step
    out = {k: np.asarray(v) for k, v in rec.items()}
    for k, v in init.items():
        out["init_" + k] = v
    for k, v in adam0.items():
        out["adam_" + k] = v
    out["dump_from"] = np.array(args.dump_from)
    for k in params_log[0]:
        out["after_" + k] = np.stack([p[k] for p in params_log])
    gkeys = sorted(set().union(*[g.keys() for g in grads_log]))
    for k in gkeys:
        out[k] = np.stack([g[k] for g in grads_log])
    np.savez(args.out, **out)
    print("wrote", args.out, "iterations", args.iters)


def adam_state(sess, vs):
    """The Adam slots of every giver's two optimisers for its own η (m, v per layer) and their
    β powers, keyed ``{inc|cost}_{m|v}_{giver}_{layer}`` and ``{inc|cost}_b{1|2}p_{giver}``."""
    opts = list(_OPT.values())  # creation order: agent 0 reward, agent 0 cost, agent 1 reward, ...
    out = {}
    for i, per in enumerate(vs["eta"]):
        for kind, opt in (("inc", opts[2 * i]), ("cost", opts[2 * i + 1])):
            for l, v in enumerate(per):
                out[f"{kind}_m_{i}_{l}"] = sess.run(opt.get_slot(v, "m"))
                out[f"{kind}_v_{i}_{l}"] = sess.run(opt.get_slot(v, "v"))
            b1, b2 = opt._get_beta_accumulators()
            out[f"{kind}_b1p_{i}"], out[f"{kind}_b2p_{i}"] = sess.run([b1, b2])
    return out


def mode_race(args):
    """Same state, same data, the combined step repeated: spread of η."""
    tf, config, env, agents, sess = build(args)
    from lio.alg import train_lio

    vs = variables(tf, args.n_agents)
    eps = config.lio.epsilon_start
    allvars = tf.global_variables()
    # warm up a few iterations (clean) so Adam has a history, then freeze one iteration's data
    wrapped = _Session(sess, "clean")
    for _it in range(args.iters):
        bufs, _ = train_lio.run_episode(sess, env, agents, eps, prime=False)
        for a in agents:
            a.update(sess, bufs[a.agent_id], eps)
        bufs_new, _ = train_lio.run_episode(sess, env, agents, eps, prime=True)
        for a in agents:
            a.train_reward(wrapped, bufs, bufs_new, eps)
        for a in agents:
            a.update_main(sess)
    bufs, _ = train_lio.run_episode(sess, env, agents, eps, prime=False)
    for a in agents:
        a.update(sess, bufs[a.agent_id], eps)
    bufs_new, _ = train_lio.run_episode(sess, env, agents, eps, prime=True)
    state = sess.run(allvars)
    results = {}
    for step in ("clean", "racy"):
        etas = []
        for _r in range(args.repeats):
            for v, val in zip(allvars, state):
                v.load(val, sess)
            w = _Session(sess, step)
            for a in agents:
                a.train_reward(w, bufs, bufs_new, eps)
            etas.append(read_params(sess, {"eta": vs["eta"]}))
        results[step] = etas
    eta0 = dict(zip([v.op.name for v in allvars], state))
    out = {}
    for step, etas in results.items():
        for k in etas[0]:
            out[f"{step}_{k}"] = np.stack([e[k] for e in etas])
    for _i, per in enumerate(vs["eta"]):
        for l, v in enumerate(per):
            out.setdefault(f"before_eta_{l}", []).append(eta0[v.op.name])
    for l in range(5):
        out[f"before_eta_{l}"] = np.stack(out[f"before_eta_{l}"])
    np.savez(args.out, **out)
    print("wrote", args.out)


def mode_probe(args):
    tf, _config, _env, agents, sess = build(args)
    from lio.utils import util

    vs = variables(tf, args.n_agents)
    data = dict(np.load(args.probe_in))
    write_params(sess, vs, data, groups=("theta_main", "eta"))
    # the prime network holds θ̂ in the probe file
    for i, per in enumerate(vs["theta_prime"]):
        for l, v in enumerate(per):
            v.load(data[f"theta_prime_{l}"][i], sess)
    obs = data["obs"]  # [R, N, obs]
    action = data["action"]  # [R, N]
    out = {}
    for e_name, e in (("train", float(data["eps"])), ("eval", 0.0)):
        for net, tensor_name in (("main", "probs"), ("prime", "probs_prime")):
            per_agent = []
            for a in agents:
                per_agent.append(sess.run(getattr(a, tensor_name), {a.obs: obs[:, a.agent_id], a.epsilon: e}))
            out[f"probs_{net}_{e_name}"] = np.stack(per_agent, 1)  # [R, N, A]
    gives = []
    for r in range(obs.shape[0]):
        rows = []
        for a in agents:
            g = np.array(a.give_reward(obs[r, a.agent_id], list(action[r]), sess), dtype=np.float64)
            g[a.agent_id] = 0  # as run_episode
            rows.append(g)
        gives.append(np.stack(rows))
    out["give"] = np.stack(gives)  # [R, N(giver), N]
    # the raw reward function (sigmoid) batched, for the training-time path
    raw = []
    for a in agents:
        raw.append(
            sess.run(
                a.reward_function,
                {
                    a.obs: obs[:, a.agent_id],
                    a.action_others: util.get_action_others_1hot_batch(list(action), a.agent_id, a.l_action),
                },
            )
        )
    out["reward_function"] = np.stack(raw, 1)
    np.savez(args.out, **out)
    print("wrote", args.out)


def mode_sample(args):
    tf, _config, env, agents, sess = build(args)
    from lio.alg import train_lio

    vs = variables(tf, args.n_agents)
    if args.init_in:
        write_params(sess, vs, dict(np.load(args.init_in)))
    lengths, first_actions, success, returns = [], [], [], []
    for _ep in range(args.episodes):
        bufs, done = train_lio.run_episode(sess, env, agents, args.eps, prime=False)
        lengths.append(len(bufs[0].obs))
        first_actions.append(list(bufs[0].action_all[0]))
        success.append(int(done == 1))
        returns.append(sum(np.sum(b.reward) for b in bufs))
    np.savez(
        args.out,
        length=np.array(lengths),
        first_action=np.array(first_actions),
        success=np.array(success),
        ret=np.array(returns),
    )
    print("wrote", args.out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("mode", choices=("train", "race", "probe", "sample"))
    ap.add_argument("--reference", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--n-agents", type=int, default=2)
    ap.add_argument("--min-lever", type=int, default=1)
    ap.add_argument("--greedy", type=int, default=0)
    ap.add_argument("--iters", type=int, default=1)
    ap.add_argument("--seed", type=int, default=12341)
    ap.add_argument("--step", choices=("clean", "racy"), default="clean")
    ap.add_argument("--threads", type=int, default=1, help="TF intra/inter-op threads (0 = TF default)")
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument(
        "--dump-from", type=int, default=0, help="train: record only the iterations from this one on"
    )
    ap.add_argument("--probe-in", default="")
    ap.add_argument("--init-in", default="")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--eps", type=float, default=0.5)
    args = ap.parse_args()
    _shim(args.reference)
    {"train": mode_train, "race": mode_race, "probe": mode_probe, "sample": mode_sample}[args.mode](args)


if __name__ == "__main__":
    main()
