"""Every public constructor and config field validates its inputs, with a ``ValueError`` (for the
config: ``ConfigError``) whose message names the argument — never a silent coercion, never an
error from deep inside torch later on."""

from __future__ import annotations

import math
import re

import pytest
import torch

from pimbot_rl.envs import EscapeRoomEnv, IteratedPrisonersDilemmaEnv
from pimbot_rl.modules import AgentMLP, IncentiveNet, PolicyNet
from pimbot_rl.objectives.lio import LIOLoss
from pimbot_rl.objectives.pg import PGLoss
from pimbot_rl.trainers import AlgorithmConfig, ConfigError, EnvConfig, TrainConfig, Trainer
from pimbot_rl.transforms import build_transforms

ENV_CASES = [
    (lambda: EscapeRoomEnv(1, 1), "n_agents"),
    (lambda: EscapeRoomEnv(2.0, 1), "n_agents"),
    (lambda: EscapeRoomEnv(True, 1), "n_agents"),
    (lambda: EscapeRoomEnv(3, 3), "min_at_lever"),
    (lambda: EscapeRoomEnv(3, 0), "min_at_lever"),
    (lambda: EscapeRoomEnv(3, "1"), "min_at_lever"),
    (lambda: EscapeRoomEnv(2, 1, max_steps=0), "max_steps"),
    (lambda: EscapeRoomEnv(2, 1, max_steps=2.5), "max_steps"),
    (lambda: EscapeRoomEnv(2, 1, randomize="no"), "randomize"),
    (lambda: EscapeRoomEnv(2, 1, randomize=2), "randomize"),
    (lambda: EscapeRoomEnv(2, 1, batch_size=(0,)), "batch_size"),
    (lambda: EscapeRoomEnv(2, 1, batch_size=(-3,)), "batch_size"),
    (lambda: EscapeRoomEnv(2, 1, batch_size=(2.5,)), "batch_size"),
    (lambda: EscapeRoomEnv(2, 1, batch_size="4"), "batch_size"),
    (lambda: EscapeRoomEnv(2, 1, validate_inputs="yes"), "validate_inputs"),
    (lambda: IteratedPrisonersDilemmaEnv(max_steps=0), "max_steps"),
    (lambda: IteratedPrisonersDilemmaEnv(batch_size=(2, 0)), "batch_size"),
]

MODULE_CASES = [
    (lambda: AgentMLP(0, (4,), 3, 2), "in_features"),
    (lambda: AgentMLP(7, (4,), 3, 2.5), "n_agents"),
    (lambda: AgentMLP(7, (4, 0), 3, 2), "hidden"),
    (lambda: AgentMLP(7, (4.5,), 3, 2), "hidden"),
    (lambda: AgentMLP(7, 4, 3, 2), "hidden"),
    (lambda: AgentMLP(7, (4,), 3, 2, param_shape=(0,)), "param_shape"),
    (lambda: AgentMLP(7, (4,), 3, 2, param_shape=3), "param_shape"),
    (lambda: AgentMLP(7, (4,), 3, 2, param_shape=(2,), generators=[torch.Generator()]), "generators"),
    (lambda: PolicyNet(7, 0, 2), "n_actions"),
    (lambda: PolicyNet(7, 3, 2, epsilon=1.5), "epsilon"),
    (lambda: PolicyNet(7, 3, 2, epsilon=math.nan), "epsilon"),
    (lambda: PolicyNet(7, 3, 1.5), "n_agents"),
    (lambda: IncentiveNet(7, 3, 2, r_max=0.0), "r_max"),
    (lambda: IncentiveNet(7, 3, 2, r_max=math.inf), "r_max"),
    (lambda: IncentiveNet(7, 3, 2, r_max=math.nan), "r_max"),
    (lambda: IncentiveNet(7, 3, 2, r_max="2"), "r_max"),
    (lambda: IncentiveNet(7, -1, 2), "n_actions"),
]


def _nets(n: int = 2, shape=()):
    return PolicyNet(4 * n - 1, 3, n, param_shape=shape), IncentiveNet(4 * n - 1, 3, n, param_shape=shape)


OBJECTIVE_CASES = [
    (lambda: LIOLoss(*_nets(), lookahead_lr=-1.0), "lookahead_lr"),
    (lambda: LIOLoss(*_nets(), lookahead_lr=math.inf), "lookahead_lr"),
    (lambda: LIOLoss(*_nets(), lookahead_lr=math.nan), "lookahead_lr"),
    (lambda: LIOLoss(*_nets(), lookahead_lr=0.1, gamma=1.01), "gamma"),
    (lambda: LIOLoss(*_nets(), lookahead_lr=0.1, gamma=math.nan), "gamma"),
    (lambda: LIOLoss(*_nets(), lookahead_lr=0.1, entropy_coeff=-0.1), "entropy_coeff"),
    (lambda: LIOLoss(*_nets(), lookahead_lr=0.1, cost_coeff=math.inf), "cost_coeff"),
    (lambda: LIOLoss(*_nets(), lookahead_lr="0.1"), "lookahead_lr"),
    (lambda: LIOLoss(_nets(2)[0], _nets(3)[1], lookahead_lr=0.1), "agents"),
    (lambda: LIOLoss(_nets(2, (2,))[0], _nets(2)[1], lookahead_lr=0.1), "seed dims"),
    (lambda: LIOLoss(torch.nn.Linear(2, 2), _nets()[1], lookahead_lr=0.1), "PolicyNet"),
    (lambda: PGLoss(_nets()[0], gamma=-0.5), "gamma"),
    (lambda: PGLoss(_nets()[0], entropy_coeff=math.nan), "entropy_coeff"),
]


@pytest.mark.parametrize("make,field", ENV_CASES + MODULE_CASES + OBJECTIVE_CASES)
def test_constructors_reject_invalid_arguments_naming_them(make, field):
    with pytest.raises((ValueError, TypeError), match=field):
        make()


ER = dict(n_agents=3, stay_action=1, r_max=2.0, n_actions=3)


@pytest.mark.parametrize(
    "manipulation,defence,field",
    [
        (
            {"name": "bypass_policy", "action": 3},
            None,
            r"manipulation\.action: must be an action in \[0, 3\)",
        ),
        ({"name": "toggle_bypass", "action": 9}, None, r"manipulation\.action"),
        ({"name": "scaled_incentive", "serving_actions": [0, 4]}, None, r"manipulation\.serving_actions"),
        ({"name": "fake_incentive", "agent": 3}, None, r"manipulation\.agent"),
        (None, {"name": "sanity_bound", "receivers": [3]}, r"defence\.receivers"),
        ({"name": "nope"}, None, r"manipulation: unknown name 'nope'; accepted: none, "),
        (None, {"name": "nope"}, r"defence: unknown name 'nope'; accepted: none, "),
    ],
)
def test_registry_checks_actions_and_agents_against_the_game(manipulation, defence, field):
    with pytest.raises(ValueError, match=field):
        build_transforms(manipulation, defence, **ER)


@pytest.fixture(scope="module")
def run_fields():
    """This module's configs (tests/conftest.py): one seed, 2 episodes, evaluated after each."""
    return dict(n_seeds=1, episodes=2, eval_every=1, n_eval=1)


#: the run directory of configs that must fail before they write anything
NOWHERE = "/nonexistent/never"


CONFIG_CASES = [
    ("env.kind", dict(env=EnvConfig(kind="gridworld"))),
    ("env.name", dict(env=EnvConfig(name=""))),
    ("env.max_steps", dict(env=EnvConfig(max_steps=0))),
    ("env.n_agents", dict(env=EnvConfig(kind="ipd", n_agents=3))),
    ("env.randomize", dict(env=EnvConfig(randomize="yes"))),
    ("env.options", dict(env=EnvConfig(options=[1]))),
    ("env.reference", dict(env=EnvConfig(reference="x"))),
    ("algorithm.policy_hidden", dict(algorithm=AlgorithmConfig(policy_hidden=[64, 0]))),
    ("algorithm.incentive_hidden", dict(algorithm=AlgorithmConfig(incentive_hidden=[]))),
    ("algorithm.r_max", dict(algorithm=AlgorithmConfig(r_max=math.inf))),
    ("algorithm.lr_incentive", dict(algorithm=AlgorithmConfig(lr_incentive=math.nan))),
    ("algorithm.epsilon_end", dict(algorithm=AlgorithmConfig(epsilon_end=-0.5))),
    ("algorithm.epsilon_div", dict(algorithm=AlgorithmConfig(epsilon_div=0))),
    ("algorithm.lookahead_models_adversary", dict(algorithm=AlgorithmConfig(lookahead_models_adversary=1))),
    ("algorithm.separate_givers", dict(algorithm=AlgorithmConfig(separate_givers="auto"))),
    ("adversary", dict(adversary=True)),
    ("adversary", dict(adversary=-1)),
    ("manipulation", dict(manipulation={"value": 3})),
    ("defence", dict(defence=5)),
    ("seeds", dict(seeds=[1, 1])),
    ("seeds", dict(seeds=[1.5])),
    ("seeds", dict(seeds=[])),
    ("n_seeds", dict(n_seeds=True)),
    ("eval_every", dict(eval_every=0)),
    ("n_eval", dict(n_eval=2.0)),
    ("checkpoint_every", dict(checkpoint_every=-1)),
    ("threads", dict(threads=0)),
    ("run_dir", dict(run_dir="")),
    ("logger", dict(logger=["tensorboard"])),
    ("logger", dict(logger=3)),
    ("resume", dict(resume="true")),
    ("progress", dict(progress=None)),
    ("device", dict(device="gpu0")),
    ("device", dict(device="")),
    ("device", dict(device=0)),
]


@pytest.mark.parametrize("field,kw", CONFIG_CASES, ids=[f"{f}-{i}" for i, (f, _) in enumerate(CONFIG_CASES)])
def test_config_fields_are_validated_naming_the_field(make_cfg, field, kw):
    with pytest.raises(ConfigError, match="^" + re.escape(field)):
        make_cfg(NOWHERE, **kw).validate()


def test_config_from_dict_rejects_non_mappings():
    for bad in (None, [1, 2], "env=er_2_1"):
        with pytest.raises(ConfigError, match="config"):
            TrainConfig.from_dict(bad)
    with pytest.raises(ConfigError, match="env: expected a mapping"):
        TrainConfig.from_dict({"env": [1]})


@pytest.mark.parametrize(
    "kw,field",
    [
        (dict(env=EnvConfig(options={"speed": 3})), "env"),
        (
            dict(manipulation={"name": "fake_incentive", "value": "lots"}),
            "manipulation=fake_incentive: value",
        ),
        (dict(manipulation={"name": "bypass_policy", "action": 5}), "manipulation.action"),
        (dict(manipulation={"name": "fake_incentive", "valu": 3}), "manipulation.valu"),
        (dict(env=EnvConfig(name="ipd", kind="ipd"), manipulation={"name": "bypass_policy"}), "stay"),
    ],
)
def test_trainer_turns_construction_errors_into_config_errors(make_cfg, kw, field):
    """Bug (fixed): an unknown ``env.options`` key was a raw TypeError from the env
    constructor, which the CLI did not catch (a traceback)."""
    with pytest.raises(ConfigError, match=field):
        Trainer(make_cfg(NOWHERE, **kw))
