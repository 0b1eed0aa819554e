"""The helpers of ``pimbot-rl reproduce | aggregate`` under their earlier module.

A re-export, kept for users' imports.

The commands themselves are :mod:`pimbot_rl.cli.reproduce`, :mod:`pimbot_rl.cli.aggregate` and
:mod:`pimbot_rl.cli.evaluate`; what they call lives in :mod:`pimbot_rl.experiments.reproduce`
and :mod:`pimbot_rl.experiments.aggregate`. Nothing inside the package imports this module.
"""

from __future__ import annotations

from pimbot_rl.experiments.aggregate import sweep_summary
from pimbot_rl.experiments.reproduce import DEFAULT_SEEDS, PATH_OPTIONS, QUICK, default_root, portable_command

__all__ = ["DEFAULT_SEEDS", "PATH_OPTIONS", "QUICK", "default_root", "portable_command", "sweep_summary"]
