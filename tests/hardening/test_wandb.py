"""wandb never blocks, never needs the network, and a missing or broken wandb never stops
training: the run still trains and writes eval.csv (and the CSV logger still works)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pandas as pd
import pytest
from torchrl.record import loggers as trl_loggers

from pimbot_rl.trainers import Trainer


@pytest.fixture(scope="module")
def run_fields():
    """This module's runs (tests/conftest.py): checkpointed every 5, with the csv and wandb loggers."""
    return dict(checkpoint_every=5, logger=["csv", "wandb"])


def _assert_trained(run_dir: Path) -> None:
    df = pd.read_csv(run_dir / "eval.csv")
    assert sorted(df.episode.unique()) == [5, 10]
    assert (run_dir / "checkpoint.pt").exists()
    assert list((run_dir / "logs").rglob("*.csv")), "the csv logger stopped working too"


def test_wandb_not_importable(tmp_path, make_cfg, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` raises ImportError
    monkeypatch.setattr("torchrl.record.loggers.wandb._has_wandb", True)  # (the module thinks it is there)
    Trainer(make_cfg()).train()
    _assert_trained(tmp_path / "run")
    assert "could not start the wandb logger" in caplog.text


def test_wandb_init_raises(tmp_path, make_cfg, monkeypatch, caplog):
    class Broken:
        def __init__(self, *a, **k):
            raise RuntimeError("wandb.init: network unreachable")

    monkeypatch.setattr(trl_loggers, "WandbLogger", Broken)
    Trainer(make_cfg()).train()
    _assert_trained(tmp_path / "run")
    assert "network unreachable" in caplog.text


def test_wandb_logging_raises_mid_run(tmp_path, make_cfg, monkeypatch, caplog):
    class Flaky:
        def __init__(self, *a, **k):
            self.calls = 0

        def log_hparams(self, cfg):
            raise OSError("disk full")

        def log_metrics(self, metrics, step=None):
            self.calls += 1
            raise ConnectionError("lost the wandb service")

    monkeypatch.setattr(trl_loggers, "WandbLogger", Flaky)
    Trainer(make_cfg()).train()
    _assert_trained(tmp_path / "run")
    assert "disabling it" in caplog.text


def test_wandb_defaults_to_offline_mode(make_cfg, monkeypatch):
    seen = {}

    class Recorder:
        def __init__(self, *a, **k):
            seen.update(k, env_mode=os.environ.get("WANDB_MODE"))

        def log_hparams(self, cfg):
            pass

        def log_metrics(self, metrics, step=None):
            pass

    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setattr(trl_loggers, "WandbLogger", Recorder)
    Trainer(make_cfg()).train()
    assert seen["mode"] == "offline" and seen["env_mode"] == "offline"


@pytest.mark.slow
def test_real_wandb_runs_offline_without_network(tmp_path, make_cfg, monkeypatch):
    """The installed wandb, for real, with the network made unusable: it must log offline."""
    pytest.importorskip("wandb")
    monkeypatch.delenv("WANDB_MODE", raising=False)
    for var in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy"):
        monkeypatch.setenv(var, "http://127.0.0.1:9")  # a closed port: any network call fails fast
    monkeypatch.setenv("WANDB_API_KEY", "")
    Trainer(make_cfg()).train()
    _assert_trained(tmp_path / "run")
    offline = list((tmp_path / "run").rglob("offline-run-*"))
    assert offline, "wandb did not write an offline run"
