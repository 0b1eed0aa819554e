"""Parity: the trainer's rollout and ``env.rollout`` with the public policy record the same data.

The trainer steps the game core directly (:func:`pimbot_rl.trainers.rollout.rollout`); a user
writes ``env.rollout(T, make_lio_policy(policy, incentive, act_transforms=[...]))``. Both run
the one act step of :mod:`pimbot_rl.transforms.act`. With scripted randomness (the same
per-seed uniforms for the moves, the same per-seed streams for stochastic transforms) they must
give identical tensordicts: every key the trainer records is in the ``env.rollout`` output
with the same value on every valid step, the other keys of ``env.rollout`` are only the env's
own bookkeeping, and the LIO loss computes the same inner step from both. Every manipulation
and defence of the registries is checked on ER(2, 1), ER(4, 2) and the IPD.
"""

from __future__ import annotations

import pytest
import torch

from pimbot_rl.envs.registry import make_core, make_env
from pimbot_rl.modules import IncentiveNet, PolicyNet, make_lio_policy
from pimbot_rl.objectives import LIOLoss
from pimbot_rl.rng import SeedStreams
from pimbot_rl.trainers.rollout import rollout
from pimbot_rl.transforms import DEFENCES, MANIPULATIONS, build_transforms

GAMES = {
    "er_2_1": ("escape_room", {"n_agents": 2, "min_at_lever": 1}, 2.0),
    "er_4_2": ("escape_room", {"n_agents": 4, "min_at_lever": 2}, 2.0),
    "ipd": ("ipd", {}, 3.0),
}
#: one parity case per registry entry: the config (beyond its name) per game (``None``: any game)
PARITY_CASES = {
    "manipulation": {
        "none": {},
        "partial_communication": {},
        "fake_incentive": {"value": 10.0},
        "bypass_policy": {"ipd": {"action": 1}},
        "reverse_policy": {},
        "scaled_incentive": {},
        "random_incentive": {},
        "toggle_bypass": {"period": 2, "start_bypassed": False, "ipd": {"action": 1, "period": 2}},
        # learn-time attacks: the act step must still be the env's (they change what k learns for)
        "learned_incentive": {},
        "learned_policy": {},
    },
    "defence": {
        "none": {},
        "sanity_bound": {},
        "contrast_trust": {"warmup": 1},
        "outcome_trust": {"warmup": 1},
    },
}
#: keys of env.rollout that the trainer does not record: the env's own bookkeeping, i.e. the
#: root copies of every observation (from the reset or the previous step), the next step's
#: observation and counter (the next row holds them) and the root done flags
ENV_ONLY_NEXT = {("next", "agents", "observation"), ("next", "step_count")}
ROOT_DONE = {"done", "terminated", "truncated"}
SEEDS, EPISODES, EPSILON = [3, 11], 6, 0.5


def _config(kind: str, name: str, game: str) -> dict:
    spec = dict(PARITY_CASES[kind][name])
    per_game = {g: spec.pop(g) for g in list(spec) if g in GAMES}
    return {"name": name, **per_game.get(game, spec)}


def test_every_registry_entry_has_a_parity_case():
    """A manipulation or defence added to a registry must join the parity test."""
    assert set(PARITY_CASES["manipulation"]) == set(MANIPULATIONS)
    assert set(PARITY_CASES["defence"]) == set(DEFENCES)


def _setup(game: str, manipulation: dict, defence: dict):
    kind, kw, r_max = GAMES[game]
    core = make_core(kind, **kw)
    gens = [torch.Generator().manual_seed(s) for s in SEEDS]
    shape = (len(SEEDS),)
    policy = PolicyNet(core.obs_dim, core.n_actions, core.n_agents, (8,), shape, EPSILON, gens)
    incentive = IncentiveNet(core.obs_dim, core.n_actions, core.n_agents, (8,), r_max, shape, gens)

    def transforms():
        return build_transforms(
            manipulation,
            defence,
            n_agents=core.n_agents,
            stay_action=core.stay_action,
            r_max=r_max,
            n_actions=core.n_actions,
            seeds=SEEDS,
        )

    return kind, kw, core, policy, incentive, transforms


def _valid_equal(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a[valid], b[valid])


CASES = [
    (game, kind, name)
    for game in GAMES
    for kind in ("manipulation", "defence")
    for name in PARITY_CASES[kind]
    if not (kind == "defence" and name == "none")  # covered by manipulation=none
]


@pytest.mark.parametrize(("game", "kind", "name"), CASES, ids=[f"{g}-{n}" for g, _, n in CASES])
def test_trainer_rollout_equals_env_rollout_with_the_public_policy(game, kind, name):
    cfg = _config(kind, name, game)
    manipulation, defence = (cfg, None) if kind == "manipulation" else (None, cfg)
    env_kind, env_kw, core, policy, incentive, transforms = _setup(game, manipulation, defence)
    act_trainer, learn = transforms()
    act_public, _ = transforms()

    # the trainer's route
    streams = SeedStreams(SEEDS)
    td_trainer = rollout(
        core, policy, incentive, (len(SEEDS), EPISODES), streams, epsilon=EPSILON, act_transforms=act_trainer
    )
    t_len = td_trainer.batch_size[-1]

    # the public route: the same per-seed uniforms, scripted into the policy's sampler
    u = SeedStreams(SEEDS).uniform((core.max_steps, EPISODES, core.n_agents))  # [S, T, E, N]
    step = iter(range(core.max_steps))
    actor = make_lio_policy(
        policy, incentive, act_transforms=act_public, uniform=lambda shape: u[:, next(step)]
    )
    env = make_env(env_kind, batch_size=(len(SEEDS), EPISODES), **env_kw)
    td_env = env.rollout(t_len, actor, break_when_any_done=False)

    valid = td_trainer["valid"]
    trainer_keys = {k for k in td_trainer.keys(True, True) if k != "valid"}
    env_keys = set(td_env.keys(True, True))
    assert trainer_keys <= env_keys, trainer_keys - env_keys
    observed = set(env.full_observation_spec.keys(True, True)) - trainer_keys
    assert env_keys - trainer_keys == observed | ENV_ONLY_NEXT | ROOT_DONE, env_keys - trainer_keys
    for key in sorted(trainer_keys, key=str):
        assert _valid_equal(td_trainer[key], td_env[key], valid), key
    # ... so the LIO loss takes the same inner step from either
    loss = LIOLoss(policy, incentive, lookahead_lr=0.1, act_transforms=act_public, learn_transforms=learn)
    td_env.set("valid", valid)
    for a, b in zip(loss.lookahead(td_trainer).next_params, loss.lookahead(td_env).next_params):
        assert torch.equal(a, b)
