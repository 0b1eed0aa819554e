"""Fixtures shared by every test package: short training runs under ``tmp_path``.

A test asks for ``make_cfg`` (a config) or ``train_run`` (a trained run's ``eval.csv``); both
take a run name (a directory under ``tmp_path``; an absolute path is used as is) and
:class:`~pimbot_rl.trainers.TrainConfig` fields. A module whose runs share other settings
overrides ``run_fields``::

    @pytest.fixture(scope="module")
    def run_fields():
        return dict(episodes=60, eval_every=20, n_eval=4, checkpoint_every=20)

Fields are merged in that order: :data:`_common.TINY_RUN`, the module's ``run_fields``, the
call's own. A module-scoped fixture (which cannot use ``tmp_path``) calls
:func:`_common.small_config` with ``**run_fields`` itself.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch
from _common import small_config, train_and_read

from pimbot_rl.trainers import TrainConfig


@pytest.fixture(scope="module")
def run_fields() -> dict[str, Any]:
    """The settings every run of a module shares beyond :data:`_common.TINY_RUN` (none here)."""
    return {}


@pytest.fixture
def make_cfg(tmp_path: Path, run_fields: dict[str, Any]) -> Callable[..., TrainConfig]:
    """``make_cfg(name="run", **fields)``: a short run's config, writing to ``tmp_path / name``."""

    def make(name: str | Path = "run", /, **fields: Any) -> TrainConfig:
        return small_config(tmp_path / name, **{**run_fields, **fields})

    return make


@pytest.fixture
def train_run(make_cfg: Callable[..., TrainConfig]) -> Callable[..., pd.DataFrame]:
    """``train_run(name="run", **fields)``: train ``make_cfg(name, **fields)``; returns its ``eval.csv``."""

    def train(name: str | Path = "run", /, **fields: Any) -> pd.DataFrame:
        return train_and_read(make_cfg(name, **fields))

    return train


@pytest.fixture
def one_intra_op_thread():
    """Run on one intra-op thread (the previous count is restored afterwards).

    The tensors of the unit tests are tiny: on a busy 2-core machine two threads made a single
    ``baddbmm`` of the policy ~500x slower (7 ms instead of 14 µs), and one thread is deterministic.
    The hardening and transform packages use it for every test (their conftest.py).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def claims_at_any_length(monkeypatch: pytest.MonkeyPatch) -> None:
    """Give every claim a verdict on runs of any length (the synthetic runs are 1 000 episodes long).

    The horizons themselves (``claims.NEEDS``: a claim on shorter runs is "not checked here")
    are tested in tests/experiments/test_quick_run.py.
    """
    from pimbot_rl.experiments.report import claims

    monkeypatch.setattr(claims, "NEEDS", {})
