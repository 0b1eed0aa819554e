"""pimbot_rl: multi-agent RL in social dilemmas — LIO incentive learning and PIMbot manipulations.

``pimbot_rl.make_env(NAME, batch_size=..., **overrides)`` builds any env preset (or kind) as a
TorchRL env (:func:`pimbot_rl.envs.registry.make_env`).
"""

from __future__ import annotations

__version__ = "0.1.0"


def __getattr__(name: str):
    # ``pimbot_rl.make_env("er_2_1", ...)`` without importing torch at ``import pimbot_rl`` (the
    # command line imports this package first, and ``pimbot-rl --help`` must stay fast)
    if name == "make_env":
        from pimbot_rl.envs.registry import make_env

        return make_env
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
