"""``python -m pimbot_rl.cli``: the same as the ``pimbot-rl`` console script (the grid's jobs run it)."""

from __future__ import annotations

from pimbot_rl.cli import main

main()
