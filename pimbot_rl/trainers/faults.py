"""Deterministic fault injection: the crash-safety tests kill a run at named points of its file writes.

``PIMBOT_RL_FAULT=NAME:N`` (or ``NAME`` for ``NAME:1``; several separated by ``;``) makes the
process kill itself with SIGKILL the ``N``-th time it reaches :func:`point` ``NAME``, exactly
as an outside ``kill -9`` landing there would. The points:

* ``pack_staged``: a pack wrote one job's pending checkpoint (before the renames);
* ``pack_committed``: a pack renamed one job's pending checkpoint over its ``checkpoint.pt``;
* ``checkpoint_saved``: a trainer wrote its (or a pack its jobs') checkpoints;
* ``eval_appended``: an evaluation's rows were appended to ``eval.csv`` (before ``status.json``).

Unset (always, outside the tests) a point costs one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

_hits: dict[str, int] = {}


def point(name: str) -> None:
    """Count a pass through the point ``name``; SIGKILL this process on the pass ``PIMBOT_RL_FAULT`` names."""
    spec = os.environ.get("PIMBOT_RL_FAULT")
    if not spec:
        return
    _hits[name] = _hits.get(name, 0) + 1
    for item in spec.split(";"):
        target, _, count = item.strip().partition(":")
        if target == name and _hits[name] == int(count or 1):
            os.kill(os.getpid(), signal.SIGKILL)
