"""pimbot_rl: multi-agent RL in social dilemmas — LIO incentive learning and PIMbot manipulations."""

from __future__ import annotations

__version__ = "0.1.0"
