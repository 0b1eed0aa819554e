"""Fixtures of the hardening tests (crash safety, safe loading, validation, fuzzing)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _one_intra_op_thread(one_intra_op_thread):
    """Tiny tensors: one intra-op thread is fastest (and deterministic) on a busy machine."""
