"""Re-export of :mod:`pimbot_rl.rng`.

The per-seed random streams moved there, below the transforms that draw from them too.
"""

from __future__ import annotations

from pimbot_rl.rng import SeedStreams, sample_categorical

__all__ = ["SeedStreams", "sample_categorical"]
