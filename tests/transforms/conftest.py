"""Fixtures of the transform tests."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_intra_op_thread():
    """Run on one intra-op thread: the tensors here are tiny, and on a busy 2-core machine two
    threads made a single ``baddbmm`` of the policy ~500x slower (7 ms instead of 14 µs)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
