"""Build the manipulation and defence transforms of a run from their config names."""

from __future__ import annotations

from typing import Any

MANIPULATIONS: dict[str, Any] = {"none": None}
DEFENCES: dict[str, Any] = {"none": None}


def build_transforms(manipulation: dict, defence: dict, **context: Any) -> tuple[list, list]:
    """Return ``(act_transforms, learn_transforms)`` for the configured manipulation/defence."""
    for kind, cfg, table in (("manipulation", manipulation, MANIPULATIONS), ("defence", defence, DEFENCES)):
        name = cfg.get("name", "none")
        if name not in table:
            raise ValueError(f"unknown {kind} {name!r}; accepted: {', '.join(sorted(table))}")
    return [], []
