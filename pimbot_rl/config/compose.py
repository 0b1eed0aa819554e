"""Composing a run's configuration with Hydra, outside a Hydra app.

:func:`compose_config` is what ``pimbot-rl quickstart``, ``evaluate`` (a transfer env), the grid's
reuse check and the Python API use; ``pimbot-rl train`` and the sweep launcher compose through
Hydra's own app but take the same :data:`CONFIG_DIR` and :data:`COMPOSE_LOCK`.

This module imports neither torch nor Hydra at import time.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pimbot_rl.config.schema import TrainConfig

#: the packaged presets: ``config.yaml`` (the defaults list) and the groups env/, algorithm/, ...
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
#: Hydra's global state is a process-wide singleton: compose one config at a time
COMPOSE_LOCK = threading.Lock()


def compose_config(overrides: Sequence[str] = ()) -> TrainConfig:
    """Compose the Hydra config with ``overrides`` and return a validated ``TrainConfig``."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from pimbot_rl.config.schema import TrainConfig

    with COMPOSE_LOCK, initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose(config_name="config", overrides=list(overrides))
    container = OmegaConf.to_container(cfg, resolve=True)
    return TrainConfig.from_dict(container).validate()
