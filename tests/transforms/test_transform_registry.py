"""``build_transforms``: config names -> transforms, and clear errors (contract item 7)."""

from __future__ import annotations

from importlib import resources

import pytest
from omegaconf import OmegaConf

from pimbot_rl.transforms import (
    DEFENCES,
    MANIPULATIONS,
    ActionContrastTrust,
    BypassPolicy,
    FakeIncentive,
    IncentiveSanityBound,
    LearnedIncentive,
    LearnedPolicy,
    OutcomeTrust,
    PartialCommunication,
    RandomIncentive,
    ReversePolicy,
    ScaledIncentive,
    ToggleBypass,
    build_transforms,
)

ER = {"n_agents": 3, "stay_action": 1, "r_max": 2.0, "n_actions": 3}
IPD = {"n_agents": 2, "stay_action": None, "r_max": 3.0, "n_actions": 2}


def test_none_builds_nothing():
    assert build_transforms({"name": "none"}, {"name": "none"}, **ER) == ([], [])
    assert build_transforms(None, None, **ER) == ([], [])


@pytest.mark.parametrize(
    ("name", "cls", "stage"),
    [
        ("partial_communication", PartialCommunication, "learn"),
        ("fake_incentive", FakeIncentive, "act"),
        ("bypass_policy", BypassPolicy, "act"),
        ("reverse_policy", ReversePolicy, "learn"),
        ("scaled_incentive", ScaledIncentive, "act"),
        ("random_incentive", RandomIncentive, "act"),
        ("toggle_bypass", ToggleBypass, "act"),
        ("learned_incentive", LearnedIncentive, "learn"),
        ("learned_policy", LearnedPolicy, "learn"),
    ],
)
def test_every_manipulation_name_builds_for_the_adversary(name, cls, stage):
    assert MANIPULATIONS[name] is cls
    act, learn = build_transforms({"name": name}, None, adversary=2, **ER)
    (t,) = act if stage == "act" else learn
    assert type(t) is cls and t.stage == stage and t.adversarial and t.agent == 2
    assert (act if stage == "learn" else learn) == []


def test_the_run_fills_in_what_a_class_takes():
    (bypass,), _ = build_transforms({"name": "bypass_policy"}, None, **ER)
    assert bypass.action == 1  # the env's stay action
    (rnd,), _ = build_transforms({"name": "random_incentive"}, None, seed=17, **ER)
    assert (rnd.low, rnd.high, rnd.seed) == (0.0, 2.0, 17)  # high = R_max: looks legitimate
    _, (bound,) = build_transforms(None, {"name": "sanity_bound"}, **IPD)
    assert (bound.low, bound.high, bound.mode, bound.receivers) == (0.0, 3.0, "clip", None)
    _, (trust,) = build_transforms(None, {"name": "contrast_trust"}, **IPD)
    assert (trust.n_actions, trust.n_param_dims) == (2, 1)  # the trainer's data has a seed dim
    _, (outcome,) = build_transforms(None, {"name": "outcome_trust"}, **IPD)
    assert (outcome.r_max, outcome.n_actions, outcome.n_param_dims) == (3.0, 2, 1)
    assert set(DEFENCES) == {"none", "sanity_bound", "contrast_trust", "outcome_trust"}
    assert (
        DEFENCES["sanity_bound"] is IncentiveSanityBound and DEFENCES["contrast_trust"] is ActionContrastTrust
    )
    assert DEFENCES["outcome_trust"] is OutcomeTrust


def test_config_values_override_the_run():
    (fake,), _ = build_transforms({"name": "fake_incentive", "value": 10}, None, **ER)
    assert float(fake.value) == 10.0
    (rnd,), _ = build_transforms({"name": "random_incentive", "high": 5.0}, None, **ER)
    assert rnd.high == 5.0
    (bypass,), _ = build_transforms({"name": "bypass_policy", "action": 2}, None, **ER)
    assert bypass.action == 2
    cfg = {"name": "scaled_incentive", "up": 3.0}
    build_transforms(cfg, None, **ER)
    assert cfg == {"name": "scaled_incentive", "up": 3.0}, "the caller's config must not be consumed"


def test_manipulation_and_defence_together():
    act, learn = build_transforms(
        {"name": "partial_communication"}, {"name": "contrast_trust", "receivers": [1, 2]}, adversary=0, **ER
    )
    assert act == [] and [type(t) for t in learn] == [PartialCommunication, ActionContrastTrust]
    assert learn[1].receivers == [1, 2]


@pytest.mark.parametrize("kind", ["manipulation", "defence"])
def test_unknown_name_is_a_value_error_naming_the_field(kind):
    cfg = {"name": "fake_incentives"}
    args = (cfg, None) if kind == "manipulation" else (None, cfg)
    with pytest.raises(ValueError, match=rf"^{kind}: unknown name 'fake_incentives'; accepted: none, "):
        build_transforms(*args, **ER)


@pytest.mark.parametrize(
    ("manipulation", "defence", "field"),
    [
        ({"name": "fake_incentive", "valu": 10}, None, r"manipulation\.valu"),
        ({"name": "bypass_policy", "in_keys": ["x"]}, None, r"manipulation\.in_keys"),
        (None, {"name": "sanity_bound", "hihg": 2.0}, r"defence\.hihg"),
        (None, {"name": "contrast_trust", "rate": 0.1, "warm_up": 3}, r"defence\.warm_up"),
    ],
)
def test_unknown_argument_is_a_value_error_naming_the_field(manipulation, defence, field):
    with pytest.raises(ValueError, match=rf"^{field}: not an argument of .*; accepted: "):
        build_transforms(manipulation, defence, **ER)


def test_arguments_of_none_are_rejected():
    with pytest.raises(ValueError, match="manipulation=none takes no arguments, got value"):
        build_transforms({"name": "none", "value": 3}, None, **ER)


def test_invalid_values_are_value_errors_naming_the_transform():
    with pytest.raises(ValueError, match=r"^manipulation=fake_incentive: value must be finite"):
        build_transforms({"name": "fake_incentive", "value": float("inf")}, None, **ER)
    with pytest.raises(ValueError, match=r"^manipulation=random_incentive: high must be >= low"):
        build_transforms({"name": "random_incentive", "low": 3.0}, None, **ER)
    with pytest.raises(ValueError, match=r"^defence=sanity_bound: mode must be"):
        build_transforms(None, {"name": "sanity_bound", "mode": "drop"}, **ER)
    with pytest.raises(ValueError, match=r"^manipulation=toggle_bypass: period must be a positive int"):
        build_transforms({"name": "toggle_bypass", "period": 0}, None, **ER)
    with pytest.raises(
        ValueError, match=r"^manipulation=learned_incentive: objective must be one of harm_team, "
    ):
        build_transforms({"name": "learned_incentive", "objective": "harm"}, None, **ER)
    with pytest.raises(ValueError, match=r"^manipulation=learned_policy: lam must be finite"):
        build_transforms({"name": "learned_policy", "objective": "exploit", "lam": float("inf")}, None, **ER)
    with pytest.raises(ValueError, match=r"^manipulation=learned_incentive: exclusive must be true or false"):
        build_transforms({"name": "learned_incentive", "exclusive": "yes"}, None, **ER)
    with pytest.raises(ValueError, match=r"^defence=outcome_trust: need 0 <= tolerance < cutoff"):
        build_transforms(None, {"name": "outcome_trust", "tolerance": 0.2, "cutoff": 0.1}, **ER)


@pytest.mark.parametrize("adversary", [-1, 3, 7])
def test_adversary_outside_the_team_errors(adversary):
    with pytest.raises(ValueError, match="adversary must be"):
        build_transforms({"name": "fake_incentive"}, None, adversary=adversary, **ER)


def test_explicit_indices_outside_the_team_error():
    """Regression: an ``agent`` (or ``receivers``) given in the config skipped the [0, N) check and
    only failed later, inside a rollout, with an IndexError."""
    with pytest.raises(ValueError, match=r"manipulation\.agent must be in \[0, 3\) for 3 agents, got 3"):
        build_transforms({"name": "fake_incentive", "agent": 3}, None, **ER)
    with pytest.raises(ValueError, match=r"defence\.receivers must be in \[0, 3\) for 3 agents, got 5"):
        build_transforms(None, {"name": "sanity_bound", "receivers": [0, 5]}, **ER)
    (t,), _ = build_transforms({"name": "fake_incentive", "agent": 1}, None, adversary=0, **ER)
    assert t.agent == 1


@pytest.mark.parametrize("name", ["bypass_policy", "toggle_bypass"])
def test_bypass_without_action_on_a_game_without_stay_action_errors_clearly(name):
    with pytest.raises(
        ValueError, match=rf"^manipulation={name}: BypassPolicy: this game has no 'stay' action; pass action="
    ):
        build_transforms({"name": name}, None, **IPD)
    (t,), _ = build_transforms({"name": name, "action": 1}, None, **IPD)
    assert t.action == 1


def _presets(group: str) -> list[str]:
    root = resources.files("pimbot_rl") / "configs" / group
    return sorted(p.name[: -len(".yaml")] for p in root.iterdir() if p.name.endswith(".yaml"))


@pytest.mark.parametrize("group", ["manipulation", "defence"])
def test_every_shipped_preset_builds(group):
    """The Hydra presets under ``pimbot_rl/configs`` are valid registry configs (ER and IPD)."""
    table = MANIPULATIONS if group == "manipulation" else DEFENCES
    names = _presets(group)
    assert set(names) == set(table), "one preset per registered name"
    for preset in names:
        text = (resources.files("pimbot_rl") / "configs" / group / f"{preset}.yaml").read_text()
        for game, extra in ((ER, {}), (IPD, {"action": 1} if "bypass" in preset else {})):
            root = OmegaConf.create({"algorithm": {"r_max": game["r_max"]}, group: OmegaConf.create(text)})
            cfg = {**OmegaConf.to_container(root[group], resolve=True), **extra}
            args = (cfg, None) if group == "manipulation" else (None, cfg)
            built = build_transforms(*args, **game)
            assert len(built[0] + built[1]) == (0 if preset == "none" else 1), preset
