"""Jobs that differ in their numeric hyperparameters pack, and each trains as it trains alone.

Issue 14's sweep over learning rates (``algorithm.lr_incentive=...,... algorithm.lr_actor=...,...
hydra/launcher=packed``) trains its jobs as row blocks of one batch. The jobs' learning rates,
cost and entropy coefficients, ``r_max`` and ε schedules then become per-row tensors (floats
where the jobs agree) and their Adams :class:`~pimbot_rl.objectives.optim.RowAdam`; every job
must still be the job alone: the same sampled actions (the columns that depend on actions only
are equal), the other floats and the weights to 1e-5, a checkpoint in the alone layout that
resumes alone (and an alone checkpoint that resumes packed).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pandas as pd
import pytest
import torch

from pimbot_rl.config.compose import compose_config
from pimbot_rl.config.schema import AlgorithmConfig, ConfigError, EnvConfig
from pimbot_rl.modules import IncentiveNet, PolicyNet
from pimbot_rl.modules.rows import per_row
from pimbot_rl.objectives import IncentiveUpdater, LIOLoss, PGLoss
from pimbot_rl.objectives.optim import RowAdam
from pimbot_rl.trainers import TrainConfig, Trainer
from pimbot_rl.trainers.io import load_checkpoint
from pimbot_rl.trainers.packed import (
    PACKED_ALGORITHM_FIELDS,
    PackedTrainer,
    group_jobs,
    pack_differences,
    pack_key,
)

EPISODES = 60

#: four jobs of ER(2,1), each differing from the defaults in several per-row fields
JOBS = {
    "default": {},
    "fast": {"lr_actor": 1e-3, "lr_incentive": 3e-3, "r_max": 3.0, "entropy_coeff": 0.05},
    "nocost": {
        "lr_cost": 1e-3,
        "cost_coeff": 0.0,
        "epsilon_start": 0.8,
        "epsilon_end": 0.2,
        "epsilon_div": 50,
    },
    "cheap": {"cost_coeff": 0.5, "epsilon_div": 20, "lr_actor": 3e-4, "r_max": 1.5, "lr_cost": 3e-5},
}


def _cfg(root: Path, name: str, seeds, episodes: int = EPISODES, /, **algorithm) -> TrainConfig:
    return TrainConfig(
        seeds=list(seeds),
        episodes=episodes,
        eval_every=30,
        n_eval=4,
        checkpoint_every=EPISODES,
        progress=False,
        logger=["csv"],
        run_dir=str(root / name),
        algorithm=AlgorithmConfig(**algorithm),
    )


def _alone(cfg: TrainConfig, root: Path) -> TrainConfig:
    return dataclasses.replace(cfg, run_dir=str(root / Path(cfg.run_dir).name))


def _same_run(packed: TrainConfig, alone: TrainConfig) -> None:
    """Equal action-derived columns; the incentive floats to 1e-5; the weights to 1e-5."""
    a, b = pd.read_csv(Path(packed.run_dir) / "eval.csv"), pd.read_csv(Path(alone.run_dir) / "eval.csv")
    assert list(a.columns) == list(b.columns) and len(a) == len(b)
    floats = [c for c in a.columns if c.startswith(("total_return", "given", "received"))]
    exact = [c for c in a.columns if c not in floats]
    assert "epsilon" in exact and "success_rate" in exact
    pd.testing.assert_frame_equal(a[exact], b[exact], check_exact=True)
    pd.testing.assert_frame_equal(a[floats], b[floats], check_exact=False, rtol=1e-5, atol=1e-5)
    x, y = (load_checkpoint(Path(c.run_dir) / "checkpoint.pt") for c in (packed, alone))
    for name in ("policy", "incentive"):
        assert len(x[name]) == len(y[name])
        for p, q in zip(x[name], y[name]):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-5)


def _same_layout(packed: dict, alone: dict) -> None:
    """The same nested entries, tensor shapes and dtypes, and the same non-tensor values."""
    assert type(packed) is type(alone), (type(packed), type(alone))
    if isinstance(packed, torch.Tensor):
        assert packed.shape == alone.shape and packed.dtype == alone.dtype
    elif isinstance(packed, dict):
        assert list(packed) == list(alone)
        for k in packed:
            if k not in ("state", "config", "last_eval", "generator", "eval_csv"):
                _same_layout(packed[k], alone[k])
        if "eval_csv" in packed:  # the files' records: as many rows (their bytes follow the floats)
            assert packed["eval_csv"]["rows"] == alone["eval_csv"]["rows"]
        if "state" in packed:  # an optimiser's: per parameter, the same entries and shapes
            assert list(packed["state"]) == list(alone["state"])
            for i in packed["state"]:
                _same_layout(packed["state"][i], alone["state"][i])
    elif isinstance(packed, (list, tuple)):
        assert len(packed) == len(alone)
        for p, q in zip(packed, alone):
            _same_layout(p, q)
    elif not isinstance(packed, float):  # (floats: the tf-style eps of the last step, the lr below)
        assert packed == alone


@pytest.fixture(scope="module")
def hparam_pack(tmp_path_factory):
    root = tmp_path_factory.mktemp("hp")
    cfgs = [
        _cfg(root / "packed", name, [2 * j, 2 * j + 1], **kw) for j, (name, kw) in enumerate(JOBS.items())
    ]
    assert len(group_jobs(cfgs)) == 1
    trainer = PackedTrainer(cfgs)
    # the rows differ: per-row tensors and RowAdams, not floats and fused Adams
    assert isinstance(trainer.hparams["lr_actor"], torch.Tensor)
    assert isinstance(trainer.hparams["r_max"], torch.Tensor)
    assert all(isinstance(o, RowAdam) for _, o in trainer.updater.optimizers())
    eps = trainer.epsilon()
    assert isinstance(eps, torch.Tensor) and eps.shape == (8,)
    trainer.train()
    return root, cfgs


@pytest.mark.parametrize("name", list(JOBS))
def test_a_job_packed_with_other_hyperparameters_is_the_job_alone(hparam_pack, name):
    root, cfgs = hparam_pack
    packed = cfgs[list(JOBS).index(name)]
    alone = _alone(packed, root / "alone")
    Trainer(alone).train()
    _same_run(packed, alone)
    a, b = (load_checkpoint(Path(c.run_dir) / "checkpoint.pt") for c in (packed, alone))
    _same_layout(a, b)
    assert a["opt_incentive"]["param_groups"][0]["lr"] == b["opt_incentive"]["param_groups"][0]["lr"]
    assert a["opt_incentive"]["param_groups"] == b["opt_incentive"]["param_groups"]
    # a job with cost_coeff 0 has no cost optimiser alone, nor in its packed checkpoint
    assert (a["opt_cost"] is None) == (b["opt_cost"] is None) == (packed.algorithm.cost_coeff == 0)
    # ε per row: the job's own schedule
    eps = pd.read_csv(Path(packed.run_dir) / "eval.csv").groupby("episode")["epsilon"].first()
    a_ = packed.algorithm
    for episode, value in eps.items():
        want = max(
            a_.epsilon_end, a_.epsilon_start - (a_.epsilon_start - a_.epsilon_end) * episode / a_.epsilon_div
        )
        assert value == pytest.approx(want, abs=1e-6)


def test_coupled_four_agent_jobs_with_other_hyperparameters_pack(tmp_path):
    """The reference learner (coupled update, N = 4, create_graph: n RowAdams over η and θ) per row."""
    variants = {
        "a": {},
        "b": {"lr_actor": 1e-3, "lr_incentive": 3e-3, "cost_coeff": 0.0, "epsilon_div": 10},
        "c": {"lr_cost": 1e-3, "r_max": 3.0, "entropy_coeff": 0.1, "epsilon_start": 0.9},
    }
    cfgs = []
    for i, (name, kw) in enumerate(variants.items()):
        c = compose_config(
            [
                "env=er_4_2",
                "algorithm=lio_reference",
                "episodes=20",
                "eval_every=10",
                "n_eval=2",
                "checkpoint_every=20",
                "progress=false",
                "logger=[csv]",
                f"seeds=[{i},{10 + i}]",
                f"run_dir={tmp_path / 'packed' / name}",
            ]
        )
        c.algorithm = dataclasses.replace(c.algorithm, **kw)
        cfgs.append(c.validate())
    assert (
        cfgs[0].algorithm.incentive_update == "coupled" and cfgs[0].resolved_lookahead_mode == "create_graph"
    )
    trainer = PackedTrainer(cfgs)
    assert len(trainer.updater.opt_incentive) == 4 and isinstance(trainer.updater.opt_incentive[0], RowAdam)
    trainer.train()
    for c in cfgs:
        alone = _alone(c, tmp_path / "alone")
        Trainer(alone).train()
        _same_run(c, alone)
        _same_layout(*(load_checkpoint(Path(x.run_dir) / "checkpoint.pt") for x in (c, alone)))


@pytest.mark.parametrize("mode", ["first_order", "create_graph"])
def test_three_agent_jobs_with_other_hyperparameters_pack(tmp_path, mode):
    """The paper's rule with N = 3: θ̂ in one copy per giver, the per-row rates after the copy dim."""
    variants = {"a": {}, "b": {"lr_actor": 1e-3, "r_max": 3.0, "epsilon_start": 0.9, "cost_coeff": 0.2}}
    cfgs = []
    for i, (name, kw) in enumerate(variants.items()):
        c = _cfg(tmp_path / "packed", name, [i], 20, lookahead_mode=mode, **kw)
        cfgs.append(
            dataclasses.replace(c, env=EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2), eval_every=10)
        )
    PackedTrainer(cfgs).train()
    for c in cfgs:
        alone = _alone(c, tmp_path / "alone")
        Trainer(alone).train()
        _same_run(c, alone)


def test_pg_jobs_with_other_hyperparameters_pack(tmp_path):
    """The PG baseline: the trainer's SGD step, the entropy bonus and ε per row."""
    variants = {"a": {}, "b": {"lr_actor": 1e-3, "entropy_coeff": 0.1, "epsilon_end": 0.3}}
    cfgs = [
        _cfg(tmp_path / "packed", n, [i, 5 + i], name="pg", **kw)
        for i, (n, kw) in enumerate(variants.items())
    ]
    trainer = PackedTrainer(cfgs)
    assert isinstance(trainer.hparams["lr_actor"], torch.Tensor) and trainer.updater is None
    trainer.train()
    for c in cfgs:
        alone = _alone(c, tmp_path / "alone")
        Trainer(alone).train()
        _same_run(c, alone)


def test_checkpoints_with_other_hyperparameters_resume_across_packing(tmp_path):
    """A packed job with its own rates resumes alone, and alone checkpoints resume in such a pack.

    The second pack joins a job without a cost optimiser (cost_coeff 0) to one with it: its
    rows of the pack's cost Adam start from zero moments, as they would have stayed packed.
    """
    half, full = EPISODES // 2, EPISODES

    def reference(name: str, seeds, kw) -> TrainConfig:  # the job alone, all the way
        ref = _cfg(tmp_path / "ref", name, seeds, full, **kw)
        if not (Path(ref.run_dir) / "eval.csv").exists():
            Trainer(ref).train()
        return ref

    # packed to half, then alone to the end = alone all the way
    jobs = {"a": ([1, 2], JOBS["fast"]), "b": ([3], JOBS["nocost"])}
    PackedTrainer([_cfg(tmp_path / "p", n, seeds, half, **kw) for n, (seeds, kw) in jobs.items()]).train()
    for name, (seeds, kw) in jobs.items():
        resumed = dataclasses.replace(_cfg(tmp_path / "p", name, seeds, full, **kw), resume=True)
        Trainer(resumed).train()
        _same_run(resumed, reference(name, seeds, kw))
    # alone to half, then packed to the end = alone all the way
    jobs = {"b": ([3], JOBS["nocost"]), "c": ([4, 5], JOBS["cheap"])}
    for name, (seeds, kw) in jobs.items():
        Trainer(_cfg(tmp_path / "q", name, seeds, half, **kw)).train()
    assert load_checkpoint(tmp_path / "q" / "b" / "checkpoint.pt")["opt_cost"] is None
    resumed = [
        dataclasses.replace(_cfg(tmp_path / "q", n, seeds, full, **kw), resume=True)
        for n, (seeds, kw) in jobs.items()
    ]
    trainer = PackedTrainer(resumed)
    # (their lr_incentive agree: a fused torch Adam; their lr_cost differ: a RowAdam)
    assert type(trainer.updater.opt_incentive[0]) is torch.optim.Adam
    assert isinstance(trainer.updater.opt_cost[0], RowAdam)
    trainer.train()
    for c, (name, (seeds, kw)) in zip(resumed, jobs.items()):
        _same_run(c, reference(name, seeds, kw))


def test_pack_key_ignores_the_per_row_hyperparameters_only(tmp_path):
    base = _cfg(tmp_path, "base", [0])
    every = {
        "lr_actor": 1e-3,
        "lr_incentive": 1e-4,
        "lr_cost": 1e-3,
        "cost_coeff": 0.0,
        "entropy_coeff": 0.1,
        "r_max": 4.0,
        "epsilon_start": 0.9,
        "epsilon_end": 0.0,
        "epsilon_div": 10,
    }
    assert set(every) == set(PACKED_ALGORITHM_FIELDS)
    for field, value in every.items():
        other = _cfg(tmp_path, field, [1], **{field: value})
        assert pack_key(other) == pack_key(base), field
        assert pack_differences(base, other) == []
    swept = _cfg(tmp_path, "every", [2], **every)
    assert pack_key(swept) == pack_key(base)
    for field, value, name in (
        ("gamma", 0.9, "algorithm.gamma"),
        ("incentive_update", "coupled", "algorithm.incentive_update"),
        ("lookahead_mode", "create_graph", "algorithm.lookahead_mode"),
        ("policy_hidden", [32, 16], "algorithm.policy_hidden"),
        ("name", "pg", "algorithm.name"),
    ):
        other = _cfg(tmp_path, field, [1], **{field: value})
        assert pack_key(other) != pack_key(base), field
        assert pack_differences(base, other) == [name]
    with pytest.raises(ValueError, match="differ in algorithm.gamma"):
        PackedTrainer([base, _cfg(tmp_path, "g", [1], gamma=0.9)])
    env = dataclasses.replace(base, env=EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2), run_dir="e")
    assert pack_key(env) != pack_key(base)


def test_bad_per_row_values_are_refused_by_name():
    # a config's bad value is still refused by the config, with its field
    with pytest.raises(ConfigError, match="algorithm.lr_actor"):
        TrainConfig(algorithm=AlgorithmConfig(lr_actor=-1e-3)).validate()
    with pytest.raises(ConfigError, match="algorithm.lr_incentive"):
        TrainConfig(algorithm=AlgorithmConfig(lr_incentive=float("nan"))).validate()
    pol, inc = PolicyNet(7, 3, 2, param_shape=(3,)), IncentiveNet(7, 3, 2, param_shape=(3,))
    two, nan = torch.tensor([1e-3, 1e-2]), torch.tensor([1e-3, float("nan"), 1e-3])
    negative = torch.tensor([1e-3, -1e-3, 1e-3])
    for name in ("lookahead_lr", "entropy_coeff", "cost_coeff"):
        kw = {"lookahead_lr": 1e-2, name: two}
        with pytest.raises(ValueError, match=f"{name}: a per-row value must have the parameter batch shape"):
            LIOLoss(pol, inc, **kw)
        with pytest.raises(ValueError, match=f"{name} must be finite"):
            LIOLoss(pol, inc, **{**kw, name: nan})
        with pytest.raises(ValueError, match=f"{name} must be finite and in \\[0.0"):
            LIOLoss(pol, inc, **{**kw, name: negative})
    # a float keeps its message
    with pytest.raises(ValueError, match="lookahead_lr must be >= 0"):
        LIOLoss(pol, inc, lookahead_lr=-1.0)
    with pytest.raises(ValueError, match="entropy_coeff: a per-row value"):
        PGLoss(pol, entropy_coeff=two)
    loss = LIOLoss(pol, inc, lookahead_lr=1e-2)
    for name in ("lr_incentive", "lr_cost"):
        kw = {"lr_incentive": 1e-3, "lr_cost": 1e-4}
        with pytest.raises(ValueError, match=f"{name}: a per-row value must have"):
            IncentiveUpdater(loss, **{**kw, name: two})
        with pytest.raises(ValueError, match=f"{name} must be finite"):
            IncentiveUpdater(loss, **{**kw, name: nan})
    with pytest.raises(ValueError, match="lr_incentive must be a finite number >= 0"):
        IncentiveUpdater(loss, lr_incentive=-1.0, lr_cost=1e-4)
    with pytest.raises(ValueError, match="r_max: a per-row value"):
        IncentiveNet(7, 3, 2, r_max=two, param_shape=(3,))
    with pytest.raises(ValueError, match=r"r_max must be finite and in \(0.0"):
        IncentiveNet(7, 3, 2, r_max=torch.tensor([1.0, 0.0, 2.0]), param_shape=(3,))
    with pytest.raises(ValueError, match="epsilon must be finite and in"):
        PolicyNet(7, 3, 2, param_shape=(3,), epsilon=torch.tensor([0.1, 1.5, 0.1]))
    with pytest.raises(ValueError, match="epsilon: a per-row value"):
        pol.set_epsilon(two)


def test_per_row_is_a_float_where_the_rows_agree():
    """The one decision: every run alone (and every pack that agrees) keeps its floats."""
    assert per_row([1e-3] * 5) == 1e-3 and isinstance(per_row([1e-3] * 5), float)
    assert per_row([0, 0]) == 0
    rows = per_row([1e-3, 1e-3, 3e-3])
    assert (
        isinstance(rows, torch.Tensor) and rows.dtype == torch.float64 and rows.tolist() == [1e-3, 1e-3, 3e-3]
    )
    trainer = Trainer(TrainConfig(n_seeds=3, episodes=4, logger=[], progress=False, run_dir="unused"))
    assert all(not isinstance(v, torch.Tensor) for v in trainer.hparams.values())
    assert isinstance(trainer.epsilon(), float)
    assert all(type(o) is torch.optim.Adam and o.defaults["fused"] for _, o in trainer.updater.optimizers())
