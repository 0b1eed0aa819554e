"""The run configuration: its schema and the Hydra composition of the packaged presets.

* :mod:`pimbot_rl.config.schema`: ``TrainConfig`` and its parts, validated (also importable
  as :mod:`pimbot_rl.trainers.config`, its earlier name);
* :mod:`pimbot_rl.config.compose`: ``compose_config`` (YAML presets + overrides -> TrainConfig).

This package sits between the envs and the trainers: the trainers read configs, and the
experiments and the command line compose them without importing each other. Importing it
loads neither torch nor Hydra; the schema (which knows the envs' games) loads on first use.

Examples:
    >>> from pimbot_rl.config import CONFIG_DIR
    >>> (CONFIG_DIR / "config.yaml").is_file()
    True
"""

from __future__ import annotations

from pimbot_rl.config.compose import COMPOSE_LOCK, CONFIG_DIR, compose_config

__all__ = ["COMPOSE_LOCK", "CONFIG_DIR", "compose_config"]
