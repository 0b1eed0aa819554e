"""``hydra/launcher=ray``: pimbot_rl's Hydra launcher on a Ray cluster (docs/SWEEPS.md, "Ray").

Hydra finds launcher plugins in the ``hydra_plugins`` namespace package; this one ships with
pimbot_rl (``pip install 'pimbot-rl[ray]'`` adds Ray itself). Importing it never imports Ray.
"""
