"""The training loop (vectorised seeds), its configuration, metrics, rollouts and run files."""

from __future__ import annotations

from pimbot_rl.config.schema import AlgorithmConfig, ConfigError, EnvConfig, TrainConfig
from pimbot_rl.trainers.callbacks import Callback
from pimbot_rl.trainers.errors import NonFiniteError
from pimbot_rl.trainers.metrics import episode_metrics, metric_columns
from pimbot_rl.trainers.trainer import Trainer, epsilon_at

__all__ = [
    "AlgorithmConfig",
    "Callback",
    "ConfigError",
    "EnvConfig",
    "NonFiniteError",
    "TrainConfig",
    "Trainer",
    "episode_metrics",
    "epsilon_at",
    "metric_columns",
]
