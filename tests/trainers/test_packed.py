"""A job trained inside a pack is the job trained alone: every condition, resume, isolation.

The packed trainer (issue 14) trains several jobs of one room as row blocks of one batch. Its
promise is the seed guarantee extended to groups: the rows of a job give the same ``eval.csv``
as the job alone (every sampled action and episode; float columns to 1e-5), under every
manipulation x defence of the registries, and each job's run directory is that of a job alone
(its checkpoint resumes alone and vice versa).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import pandas as pd
import pytest
import torch

from pimbot_rl.config.schema import EnvConfig
from pimbot_rl.trainers import TrainConfig, Trainer
from pimbot_rl.trainers.io import load_checkpoint, read_status
from pimbot_rl.trainers.packed import PackedTrainer, group_jobs, pack_key, train_packed
from pimbot_rl.transforms import DEFENCES, MANIPULATIONS

EPISODES = 100
MANIPULATION_KWARGS = {"toggle_bypass": {"period": 40}}
DEFENCE_KWARGS = {"contrast_trust": {"warmup": 5}}
PAIRS = list(itertools.product(MANIPULATIONS, DEFENCES))


def _cfg(root, name: str, seeds, manipulation="none", defence="none", **kw) -> TrainConfig:
    base = dict(
        seeds=list(seeds),
        episodes=EPISODES,
        eval_every=50,
        n_eval=4,
        checkpoint_every=EPISODES,
        progress=False,
        logger=["csv"],
        run_dir=str(root / name),
        manipulation={"name": manipulation, **MANIPULATION_KWARGS.get(manipulation, {})},
        defence={"name": defence, **DEFENCE_KWARGS.get(defence, {})},
    )
    base.update(kw)
    return TrainConfig(**base)


def _csv(cfg: TrainConfig) -> pd.DataFrame:
    return pd.read_csv(f"{cfg.run_dir}/eval.csv")


def _same_run(packed: TrainConfig, alone: TrainConfig) -> None:
    pd.testing.assert_frame_equal(_csv(packed), _csv(alone), check_exact=False, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def every_condition_packed(tmp_path_factory):
    """All manipulation x defence pairs as one pack, job j on its own seeds [2j, 2j+1]."""
    root = tmp_path_factory.mktemp("packed")
    cfgs = [_cfg(root, f"{m}-{d}", [2 * j, 2 * j + 1], m, d) for j, (m, d) in enumerate(PAIRS)]
    assert len(group_jobs(cfgs)) == 1
    results = PackedTrainer(cfgs).train()
    return root, cfgs, results


@pytest.mark.parametrize("j", range(len(PAIRS)), ids=[f"{m}-{d}" for m, d in PAIRS])
def test_a_packed_job_is_the_job_alone(tmp_path, every_condition_packed, j):
    _, cfgs, results = every_condition_packed
    packed = cfgs[j]
    alone = _cfg(tmp_path, "alone", packed.seed_list, packed.manipulation["name"], packed.defence["name"])
    Trainer(alone).train()
    assert len(_csv(packed)) == 2 * (EPISODES // 50)
    _same_run(packed, alone)
    # the job's checkpoint is the one it writes alone: same entries, same shapes, same values
    a, b = (
        load_checkpoint(f"{packed.run_dir}/checkpoint.pt"),
        load_checkpoint(f"{alone.run_dir}/checkpoint.pt"),
    )
    assert a.keys() == b.keys()
    for name in ("policy", "incentive"):
        for x, y in zip(a[name], b[name]):
            torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6)
    assert a["streams"] == b["streams"] and a["eval_streams"] == b["eval_streams"]
    assert torch.equal(a["generator"], b["generator"])
    status = read_status(packed.run_dir)
    assert status["status"] == "complete" and status["pack_jobs"] == len(PAIRS)
    assert results[j]["run_dir"] == packed.run_dir and len(results[j]["final"]["success_rate"]) == 2


def test_coupled_four_agent_jobs_pack(tmp_path):
    """The reference learner's coupled update (N = 4, create_graph) under reverse policy, bypass and a
    learned incentive attack (whose η_k is its own: the ownership must stay in its own rows)."""
    cfgs = []
    for i, m in enumerate(("none", "reverse_policy", "bypass_policy", "learned_incentive")):
        c = _cfg(tmp_path / "p", m, [3 + i, 9], m, episodes=30, eval_every=15, checkpoint_every=30)
        c.env = EnvConfig(name="er_4_2", n_agents=4, min_at_lever=2)
        c.algorithm = dataclasses.replace(
            c.algorithm,
            incentive_update="coupled",
            lookahead_mode="create_graph",
            outer_epsilon=0.0,
            adam_eps_style="tf",
            cost_units="sigmoid",
        )
        cfgs.append(c.validate())
    assert cfgs[0].resolved_lookahead_mode == "create_graph"
    PackedTrainer(cfgs).train()
    for c in cfgs:
        alone = dataclasses.replace(c, run_dir=str(tmp_path / "a" / c.manipulation["name"]))
        Trainer(alone).train()
        _same_run(c, alone)


def test_rooms_of_another_m_pack_and_each_job_is_the_job_alone(tmp_path):
    """ER(4,2) and ER(4,3) jobs train as one pack, each row in its own job's room (one M per row)."""
    cfgs = []
    for i, (m, room) in enumerate((("none", 2), ("fake_incentive", 3), ("reverse_policy", 2), ("none", 3))):
        c = _cfg(tmp_path / "p", f"{room}-{m}", [i, 7], m, episodes=30, eval_every=15, checkpoint_every=30)
        c.env = EnvConfig(name=f"er_4_{room}", n_agents=4, min_at_lever=room)
        cfgs.append(c.validate())
    assert len(group_jobs(cfgs)) == 1
    assert pack_key(cfgs[0]) != pack_key(
        dataclasses.replace(cfgs[0], env=EnvConfig(name="er_3_2", n_agents=3, min_at_lever=2))
    )
    PackedTrainer(cfgs).train()
    for c in cfgs:
        alone = dataclasses.replace(c, run_dir=str(tmp_path / "a" / Path(c.run_dir).name))
        Trainer(alone).train()
        _same_run(c, alone)
        assert (
            load_checkpoint(f"{c.run_dir}/checkpoint.pt")["config"]["env"]["min_at_lever"]
            == c.env.min_at_lever
        )
    # the rooms really differ: the same seeds and condition give another run in the other room
    other = dataclasses.replace(
        cfgs[0], env=EnvConfig(name="er_4_3", n_agents=4, min_at_lever=3), run_dir=str(tmp_path / "o")
    )
    Trainer(other).train()
    assert not _csv(other).equals(_csv(cfgs[0]))


def test_checkpoints_resume_across_packing(tmp_path):
    """A packed job's checkpoint resumes alone, and an alone job's checkpoint resumes packed."""
    full = [_cfg(tmp_path / "full", m, [1, 2], m) for m in ("none", "fake_incentive")]
    for c in full:
        Trainer(c).train()
    half = [_cfg(tmp_path / "half", m, [1, 2], m, episodes=EPISODES // 2) for m in ("none", "fake_incentive")]
    PackedTrainer(half).train()
    # job 0 continues alone, job 1 continues inside a new pack with a fresh third job
    Trainer(TrainConfig.from_dict({**half[0].to_dict(), "episodes": EPISODES, "resume": True})).train()
    _same_run(half[0], full[0])
    third = _cfg(tmp_path / "half", "third", [5], "none", episodes=EPISODES // 2)
    Trainer(third).train()  # at the same episode as job 1, so they pack
    more = [
        TrainConfig.from_dict({**c.to_dict(), "episodes": EPISODES, "resume": True}) for c in (half[1], third)
    ]
    PackedTrainer(more).train()
    _same_run(half[1], full[1])


def test_a_diverging_job_fails_alone(tmp_path):
    """Rows that go non-finite fail their job only; the rest of the pack finishes as alone."""
    bad = _cfg(tmp_path, "bad", [0, 1], "fake_incentive")
    bad = TrainConfig.from_dict({**bad.to_dict(), "manipulation": {"name": "fake_incentive", "value": 3e38}})
    good = _cfg(tmp_path, "good", [0, 1], "partial_communication")
    results = train_packed([bad, good])
    assert results[bad.run_dir]["status"] == "failed" and "non-finite" in results[bad.run_dir]["error"]
    assert read_status(bad.run_dir)["status"] == "failed"
    assert results[good.run_dir]["status"] == "complete"
    alone = _cfg(tmp_path / "alone", "good", [0, 1], "partial_communication")
    Trainer(alone).train()
    _same_run(good, alone)


def test_what_cannot_pack_is_refused_by_name(tmp_path):
    a = _cfg(tmp_path, "a", [0])
    b = TrainConfig.from_dict({**_cfg(tmp_path, "b", [0]).to_dict(), "episodes": 50})
    assert pack_key(a) != pack_key(b)
    with pytest.raises(ValueError, match="differ in episodes"):
        PackedTrainer([a, b])
    r = _cfg(tmp_path, "r", [0], env=EnvConfig(randomize=True))
    with pytest.raises(ValueError, match="randomize"):
        PackedTrainer([r, _cfg(tmp_path, "r2", [1], env=EnvConfig(randomize=True))])
    with pytest.raises(ValueError, match="share the run_dir"):
        PackedTrainer([a, _cfg(tmp_path, "a", [1])])
    assert math.isfinite(len(group_jobs([a, b, r])))


@pytest.mark.parametrize("lookahead_mode", ["first_order", "create_graph"])
def test_the_actual_step_of_hidden_rows_alone_is_the_step_of_every_row(tmp_path, monkeypatch, lookahead_mode):
    """In a pack, only the rows of a hidden (unmodelled) learn-time transform take a step other than
    the givers' model: stepping those rows again gives bit for bit what stepping every row gave."""
    conditions = ("none", "reverse_policy", "bypass_policy", "partial_communication")

    def pack(name):
        cfgs = []
        for i, m in enumerate(conditions):
            c = _cfg(tmp_path / name, m, [2 * i, 2 * i + 1], m)
            c.env = EnvConfig(name="er_4_2", n_agents=4, min_at_lever=2)
            c.algorithm = dataclasses.replace(c.algorithm, lookahead_mode=lookahead_mode)
            cfgs.append(c.validate())
        return PackedTrainer(cfgs)

    rows_only, every_row = pack("rows"), pack("every")
    # reverse policy (rows 2, 3) and partial communication (rows 6, 7) are hidden
    assert rows_only.loss._hidden_rows().tolist() == [2, 3, 6, 7]
    monkeypatch.setattr(every_row.loss, "_hidden_rows", lambda: None)
    for _ in range(4):
        losses = []
        for tr in (rows_only, every_row):
            losses.append(tr.iteration()["loss_actor"])
            tr.episode += 1
        assert torch.equal(*losses)
    for a, b in zip(rows_only.policy.parameter_list(), every_row.policy.parameter_list()):
        assert torch.equal(a, b)
    tau = rows_only.last_rollout
    la_rows, la_every = rows_only.loss.lookahead(tau), every_row.loss.lookahead(every_row.last_rollout)
    assert torch.equal(la_rows.objective, la_every.objective)
    for a, b in zip(la_rows.next_params, la_every.next_params):
        assert torch.equal(a, b)
    # the hidden rows did move differently from the givers' model of them
    actual, model = la_rows.next_params[-1], la_rows.model_params[-1].detach()
    model = model[0] if model.dim() > actual.dim() else model  # (create_graph: one copy per giver)
    moved = (actual - model).abs().flatten(1).sum(1)
    assert bool((moved[[2, 3, 6, 7]] > 0).all()) and moved[[0, 1, 4, 5]].sum() == 0
