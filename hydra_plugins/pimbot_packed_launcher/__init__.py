"""``hydra/launcher=packed``: a multirun's jobs that can share a batch train as one process.

Hydra finds launcher plugins in the ``hydra_plugins`` namespace package; this one ships with
pimbot_rl (docs/SWEEPS.md, "Packed"). The work is in :mod:`pimbot_rl.experiments.packing`.
"""
