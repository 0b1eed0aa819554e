"""NaN/inf in rewards, incentives, losses or parameters: detected, reported with the episode and
the seed(s), the run stops with ``status.json`` "failed" and the last *good* checkpoint intact.

Provoked with a test-only manipulation that injects NaN incentives for one seed from a given
episode on (registered for the test), with huge learning rates, and by corrupting parameters
between iterations.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import torch

from pimbot_rl import cli, keys
from pimbot_rl.trainers import AlgorithmConfig, Callback, NonFiniteError, Trainer
from pimbot_rl.trainers.io import load_checkpoint
from pimbot_rl.transforms import registry
from pimbot_rl.transforms._base import AgentTransform, agent_row


class NaNInjector(AgentTransform):
    """Test-only act-time manipulation: from ``start_episode`` on, agent k's incentives to the
    others are NaN in seed ``seed_index`` of the batch (the others are untouched)."""

    stage = "act"

    def __init__(
        self, agent: int = 0, start_episode: int = 0, seed_index: int = 0, value: float = float("nan")
    ):
        super().__init__(agent, in_keys=(keys.INCENTIVE,))
        self.start_episode, self.seed_index, self.value = start_episode, seed_index, value
        self.episode = 0

    def set_episode(self, episode: int) -> None:
        self.episode = int(episode)

    def transform_tensor(self, key, value, data):
        if self.episode < self.start_episode:
            return value
        mask = agent_row(value, self.agent)
        seed = torch.zeros(value.shape[0], dtype=torch.bool)
        seed[self.seed_index] = True
        mask = mask & seed.view(-1, *([1] * (value.dim() - 1)))
        return value.masked_fill(mask, self.value)


@pytest.fixture
def nan_manipulation(monkeypatch):
    monkeypatch.setitem(registry.MANIPULATIONS, "nan_injector", NaNInjector)


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): seeds [5, 7], 40 episodes, a checkpoint every 5."""
    return dict(seeds=[5, 7], episodes=40, n_eval=3, checkpoint_every=5)


def _status(run_dir: Path) -> dict:
    return json.loads((run_dir / "status.json").read_text())


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
@pytest.mark.parametrize("algorithm", ["lio", "pg"])
def test_nonfinite_incentives_stop_the_run_with_the_last_good_checkpoint(
    tmp_path, make_cfg, nan_manipulation, value, algorithm
):
    d = tmp_path / "run"
    cfg = make_cfg(
        d,
        algorithm=AlgorithmConfig(name=algorithm),
        manipulation={"name": "nan_injector", "start_episode": 17, "seed_index": 1, "value": value},
    )
    with pytest.raises(NonFiniteError) as info:
        Trainer(cfg).train()
    msg = str(info.value)
    assert "at episode 18 (iteration 18)" in msg, msg
    assert "for seeds [7] (of [5, 7])" in msg and "incentives of seeds [7]" in msg, msg
    assert "the last good checkpoint (episode 15) is kept" in msg, msg
    st = _status(d)
    assert st["status"] == "failed" and st["reason"] == msg and st["last_checkpoint_episode"] == 15
    ckpt = load_checkpoint(d / "checkpoint.pt")
    assert ckpt["episode"] == 15  # the last good one, written before the NaN
    for t in ckpt["policy"] + ckpt["incentive"]:
        assert torch.isfinite(t).all()
    df = pd.read_csv(d / "eval.csv")
    assert df.episode.max() == 15
    assert bool(torch.isfinite(torch.tensor(df.to_numpy(dtype=float))).all())


def test_nonfinite_policy_parameters_are_never_checkpointed_nor_evaluated(tmp_path, make_cfg):
    """Bug (fixed): losses are checked, but an update can still leave parameters inf/NaN with a
    finite loss (a huge step); the periodic checkpoint right after saved that state, and a NaN
    policy still samples (always action 0), so its evaluation rows looked plausible."""

    class Poison(Callback):
        def on_iteration_end(self, trainer, losses):
            if trainer.episode == 10:
                with torch.no_grad():
                    trainer.policy.parameter_list()[2][0].fill_(float("inf"))  # seed index 0

    d = tmp_path / "run"
    with pytest.raises(NonFiniteError, match=r"policy parameters at episode 10 for seeds \[5\]"):
        Trainer(make_cfg(d), callbacks=[Poison()]).train()
    assert load_checkpoint(d / "checkpoint.pt")["episode"] == 5
    assert pd.read_csv(d / "eval.csv").episode.max() == 5
    assert _status(d)["status"] == "failed"


def test_resume_after_a_failure_restarts_from_the_last_good_checkpoint(tmp_path, make_cfg, nan_manipulation):
    d = tmp_path / "run"
    bad = make_cfg(d, manipulation={"name": "nan_injector", "start_episode": 12, "seed_index": 0})
    with pytest.raises(NonFiniteError):
        Trainer(bad).train()
    # a resume of the same configuration fails again at the same place, reproducibly
    with pytest.raises(NonFiniteError, match="at episode 13"):
        Trainer(make_cfg(d, resume=True, manipulation=bad.manipulation)).train()
    assert load_checkpoint(d / "checkpoint.pt")["episode"] == 10


def test_cli_reports_divergence_in_one_line_with_exit_code_3(tmp_path, capsys):
    d = tmp_path / "run"
    with pytest.raises(SystemExit) as info:
        cli.main(["train", f"run_dir={d}", "progress=false", "episodes=20", "algorithm.lr_actor=1e30"])
    err = capsys.readouterr().err.strip()
    assert info.value.code == cli.EXIT_NONFINITE == 3
    assert "\n" not in err and err.startswith("pimbot-rl: error: training failed: non-finite")
    assert "seeds" in err and "episode" in err
    assert _status(d)["status"] == "failed"
