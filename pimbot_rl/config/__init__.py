"""The run configuration: Hydra composition of the packaged presets (:mod:`pimbot_rl.config.compose`).

The schema (``TrainConfig`` and its parts) lives in :mod:`pimbot_rl.trainers.config` for now;
this package sits between the envs and the trainers, so that the experiments and the command
line compose configs without importing each other.

Examples:
    >>> from pimbot_rl.config import CONFIG_DIR
    >>> (CONFIG_DIR / "config.yaml").is_file()
    True
"""

from __future__ import annotations

from pimbot_rl.config.compose import COMPOSE_LOCK, CONFIG_DIR, compose_config

__all__ = ["COMPOSE_LOCK", "CONFIG_DIR", "compose_config"]
