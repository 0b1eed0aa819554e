"""The contract every registered learner passes (``pimbot_rl.learners.LEARNERS``).

For each learner: it is built through the one registry, iterates with finite losses and moves
its parameters, checkpoints and resumes bit-identically, trains packed as alone (to the float
rounding by which batches of other shapes differ), and a config it cannot run is refused by
name. A learner added to the table gets these tests without writing them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pandas as pd
import pytest
import torch
from _common import small_config

from pimbot_rl.config.schema import ALGORITHMS, AlgorithmConfig, ConfigError
from pimbot_rl.learners import LEARNERS, Learner, learner_class
from pimbot_rl.trainers import Trainer
from pimbot_rl.trainers.packed import PackedTrainer


@pytest.fixture(params=sorted(LEARNERS))
def name(request) -> str:
    return request.param


def _cfg(root: Path, name: str, run: str, **kw):
    fields = {"episodes": 20, "eval_every": 5, "checkpoint_every": 10, **kw}
    return small_config(root / run, algorithm=AlgorithmConfig(name=name), **fields)


def test_the_registry_is_the_configs_vocabulary():
    assert set(LEARNERS) == set(ALGORITHMS)
    assert all(issubclass(c, Learner) and c.name == n for n, c in LEARNERS.items())
    with pytest.raises(ValueError, match="unknown algorithm 'nope'; accepted: lio, pg"):
        learner_class("nope")


def test_a_learner_iterates_and_moves_its_parameters(tmp_path, name):
    tr = Trainer(_cfg(tmp_path, name, "run"))
    assert type(tr.learner) is LEARNERS[name]
    before = [p.detach().clone() for p in tr.learner.parameters()]
    losses = tr.iteration()
    assert losses and all(bool(torch.isfinite(v).all()) for v in losses.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, tr.learner.parameters()))


def test_a_learner_resumes_bit_identically(tmp_path, name):
    whole = _cfg(tmp_path, name, "whole")
    Trainer(whole).train()
    half = _cfg(tmp_path, name, "half", episodes=10)
    Trainer(half).train()
    Trainer(dataclasses.replace(half, episodes=20, resume=True)).train()
    assert (Path(whole.run_dir) / "eval.csv").read_bytes() == (Path(half.run_dir) / "eval.csv").read_bytes()


def test_a_learner_trains_packed_as_alone(tmp_path, name):
    cfgs = [_cfg(tmp_path / "packed", name, m, manipulation={"name": m}) for m in ("none", "reverse_policy")]
    PackedTrainer(cfgs).train()
    for c in cfgs:
        alone = dataclasses.replace(c, run_dir=str(tmp_path / "alone" / Path(c.run_dir).name))
        Trainer(alone).train()
        a, b = pd.read_csv(Path(c.run_dir) / "eval.csv"), pd.read_csv(Path(alone.run_dir) / "eval.csv")
        pd.testing.assert_frame_equal(a, b, rtol=1e-5, atol=1e-5)


def test_a_learner_refuses_a_config_it_cannot_run_by_name(tmp_path, name):
    with pytest.raises(ConfigError, match="algorithm.name"):
        Trainer(_cfg(tmp_path, "nope", "bad"))
    with pytest.raises(ConfigError, match=r"algorithm\.(policy_hidden|lr_actor)"):
        Trainer(small_config(tmp_path / "bad2", algorithm=AlgorithmConfig(name=name, lr_actor=-1.0)))
