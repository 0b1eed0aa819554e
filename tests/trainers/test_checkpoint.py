"""``Trainer.load_weights``: a checkpoint's weights for evaluation, with the checks of a resume."""

from __future__ import annotations

import re

import pytest
import torch
from _common import small_config

from pimbot_rl.cli.evaluate import cmd_evaluate
from pimbot_rl.trainers import AlgorithmConfig, EnvConfig, Trainer
from pimbot_rl.trainers.io import CheckpointError, load_checkpoint

MANIPULATION = {"name": "random_incentive"}  # a transform with a state (its random stream)


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): 6 episodes, evaluated every 3, no logger, random incentives."""
    return dict(episodes=6, eval_every=3, logger=[], manipulation=MANIPULATION)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, run_fields):
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    tr = Trainer(small_config(run_dir, **run_fields))
    tr.train()
    return tr


def test_load_weights_gives_the_trained_weights_transforms_and_episode(trained, make_cfg):
    fresh = Trainer(make_cfg("fresh", n_eval=5))  # evaluation settings may differ
    assert not torch.equal(fresh.policy.parameter_list()[0], trained.policy.parameter_list()[0])
    saved = fresh.load_weights(trained.run_dir)  # a run directory: its checkpoint.pt
    assert saved.run_dir == str(trained.run_dir) and fresh.episode == trained.episode == 6
    for net in ("policy", "incentive"):
        for a, b in zip(getattr(fresh, net).parameter_list(), getattr(trained, net).parameter_list()):
            assert torch.equal(a, b)
    for a, b in zip(fresh.transforms, trained.transforms):
        assert a.streams.counter == b.streams.counter > 0
    # the rest of the training state stays the trainer's own
    assert fresh.streams.counter == 0 and fresh.updater.optimizers()[0][1].state == {}
    assert fresh.evaluate()["success_rate"].shape == (2,)


def test_load_weights_into_another_env_of_the_same_game(trained, make_cfg):
    longer = Trainer(make_cfg("t", env=EnvConfig(max_steps=8)))
    longer.load_weights(load_checkpoint(trained.run_dir / "checkpoint.pt"))
    assert torch.equal(longer.policy.parameter_list()[-1], trained.policy.parameter_list()[-1])


@pytest.mark.parametrize(
    "change,problem",
    [
        (dict(env=EnvConfig(name="er_3_1", n_agents=3)), "env.n_agents is 2 there, 3 here"),
        (dict(env=EnvConfig(name="ipd", kind="ipd")), "env.game is 'escape_room' there, 'ipd' here"),
        (dict(seed=4), r"seeds is \[0, 1\] there, \[4, 5\] here"),
        (dict(algorithm=AlgorithmConfig(policy_hidden=[8])), "algorithm.policy_hidden"),
        (dict(algorithm=AlgorithmConfig(name="pg")), "algorithm.name is 'lio' there, 'pg' here"),
        (dict(manipulation={"name": "none"}), "manipulation"),
    ],
)
def test_a_checkpoint_of_another_model_is_refused_naming_the_difference(trained, make_cfg, change, problem):
    other = Trainer(make_cfg("o", **change))
    before = [p.clone() for p in other.policy.parameter_list()]
    with pytest.raises(
        CheckpointError, match=rf"checkpoint\.pt holds the weights of another model: .*{problem}"
    ):
        other.load_weights(trained.run_dir / "checkpoint.pt")
    assert all(torch.equal(a, b) for a, b in zip(before, other.policy.parameter_list()))


def test_without_transforms_only_the_networks_must_match(trained, make_cfg):
    other = Trainer(make_cfg("o", manipulation={"name": "none"}))
    other.load_weights(trained.run_dir, transforms=False)
    assert torch.equal(other.policy.parameter_list()[0], trained.policy.parameter_list()[0])


@pytest.mark.parametrize(
    "damage,problem",
    [
        (lambda s: s["policy"][0].fill_(float("nan")), "policy parameters are not finite"),
        (lambda s: s["incentive"].pop(), "incentive parameters do not match this model"),
        (lambda s: s.pop("transforms"), "missing entry 'transforms'"),
        (lambda s: s.__setitem__("transforms", []), "transform states do not match"),
    ],
)
def test_a_damaged_checkpoint_is_refused(trained, make_cfg, damage, problem):
    state = load_checkpoint(trained.run_dir / "checkpoint.pt")
    damage(state)
    with pytest.raises(CheckpointError, match=f"^my checkpoint.*{problem}"):
        Trainer(make_cfg("d")).load_weights(state, source="my checkpoint")


def test_a_file_that_is_no_checkpoint_is_refused_unread(tmp_path, make_cfg):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"\x80\x04 not a checkpoint")
    with pytest.raises(CheckpointError, match="not a torch checkpoint archive"):
        Trainer(make_cfg("d")).load_weights(bad)


def test_evaluate_refuses_the_checkpoint_of_another_run(trained, make_cfg, capsys):
    cmd_evaluate([str(trained.run_dir), "n_eval=2"])
    assert "trained 6 episodes on er_2_1" in capsys.readouterr().out
    other = Trainer(make_cfg("other", seed=4))
    other.train()
    with pytest.raises(SystemExit) as exc:
        cmd_evaluate([str(trained.run_dir), "--checkpoint", str(other.run_dir / "checkpoint.pt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 1 and len(err) == 1, err
    assert re.match(r"pimbot-rl: error: .*checkpoint\.pt holds the weights of another model: seeds", err[0])


# ------------------------------------------------------------------- init_from (fine-tuning)
def _frozen(**kw):
    """A learner that does not move its weights (every learning rate 0)."""
    return AlgorithmConfig(lr_actor=0.0, lr_incentive=0.0, lr_cost=0.0, **kw)


def test_init_from_starts_a_fresh_run_from_another_runs_weights(trained, make_cfg):
    cfg = make_cfg("ft", algorithm=_frozen(), init_from=str(trained.run_dir), episodes=3)
    ft = Trainer(cfg)
    out = ft.train()
    assert out["episode"] == 3  # its own episode count, from 0
    for net in ("policy", "incentive"):
        for a, b in zip(getattr(ft, net).parameter_list(), getattr(trained, net).parameter_list()):
            assert torch.equal(a, b)  # nothing learnt (lr 0): still the source's weights
    assert load_checkpoint(ft.run_dir / "checkpoint.pt")["config"]["init_from"] == str(trained.run_dir)
    # a resumed run continues from its own checkpoint and does not load init_from again
    ft.policy.parameter_list()[0].data.add_(1.0)
    ft.save_checkpoint()
    again = Trainer(
        make_cfg("ft", algorithm=_frozen(), init_from=str(trained.run_dir), episodes=6, resume=True)
    )
    again.train()
    assert torch.equal(again.policy.parameter_list()[0], trained.policy.parameter_list()[0] + 1.0)


def test_init_from_takes_an_abstract_room_policy_to_the_robot_room(trained, make_cfg):
    pytest.importorskip("pybullet")
    robots = EnvConfig(name="bullet_er_2_1", kind="bullet_escape_room", options={"layout": "triangle"})
    cfg = make_cfg("robots", env=robots, init_from=str(trained.run_dir), episodes=2, eval_every=2)
    ft = Trainer(cfg)
    out = ft.train()
    assert out["episode"] == 2 and len(out["final"]["energy_0"]) == 2  # robot metrics, per seed
    ft.core.close()


def test_init_from_refuses_weights_of_another_model(trained, make_cfg, tmp_path):
    cfg = make_cfg("other", seed=4, init_from=str(trained.run_dir))
    with pytest.raises(CheckpointError, match=r"seeds is \[0, 1\] there, \[4, 5\] here"):
        Trainer(cfg).train()
    assert (tmp_path / "other" / "status.json").read_text().count('"failed"') == 1
