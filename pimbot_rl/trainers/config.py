"""The run configuration's schema under its earlier name (users' imports keep working).

It lives in :mod:`pimbot_rl.config.schema`, below the trainers (the layering of the package);
this module *is* that module (``pimbot_rl.trainers.config.TrainConfig is
pimbot_rl.config.schema.TrainConfig``).
"""

from __future__ import annotations

import sys

from pimbot_rl.config import schema as _schema

sys.modules[__name__] = _schema
