"""Helpers shared by the hardening tests."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from hypothesis import HealthCheck, settings

from pimbot_rl.trainers.io import load_checkpoint


def fuzz(max_examples: int = 25, **kw) -> settings:
    """Modest, reproducible hypothesis settings (``PIMBOT_FUZZ_SCALE=10`` fuzzes 10x more)."""
    scale = float(os.environ.get("PIMBOT_FUZZ_SCALE", "1"))
    return settings(
        max_examples=max(1, int(max_examples * scale)),
        deadline=None,
        derandomize=os.environ.get("PIMBOT_FUZZ_RANDOM") is None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
        **kw,
    )


def assert_same_run(a: Path, b: Path) -> None:
    """Two run directories hold bit-identical results: eval.csv text and every learned tensor."""
    assert (a / "eval.csv").read_text() == (b / "eval.csv").read_text()
    ca, cb = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
    assert ca["episode"] == cb["episode"]
    assert len(ca["policy"]) == len(cb["policy"]) and len(ca["incentive"]) == len(cb["incentive"])
    for x, y in zip(ca["policy"] + ca["incentive"], cb["policy"] + cb["incentive"]):
        assert torch.equal(x, y)
    assert ca["streams"] == cb["streams"] and ca["eval_streams"] == cb["eval_streams"]
    assert torch.equal(ca["generator"], cb["generator"])
