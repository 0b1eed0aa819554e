"""The training loop (vectorised seeds), its configuration, metrics, rollouts and run files."""

from __future__ import annotations

from pimbot_rl.trainers.config import AlgorithmConfig, ConfigError, EnvConfig, TrainConfig
from pimbot_rl.trainers.metrics import episode_metrics
from pimbot_rl.trainers.trainer import Callback, NonFiniteError, Trainer, epsilon_at, metric_columns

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
