"""Fixtures of the transform tests."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _one_intra_op_thread(one_intra_op_thread):
    """Run on one intra-op thread: the tensors here are tiny (see tests/conftest.py)."""
