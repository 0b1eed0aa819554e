"""Learners as plug-ins: one module each, one line of :data:`LEARNERS` (see :mod:`pimbot_rl.learners.base`).

``lio`` (LIO: the presets ``algorithm=lio`` and ``algorithm=lio_reference``) and ``pg``
(independent policy gradient).
"""

from __future__ import annotations

from pimbot_rl.learners.base import Collect, Learner, LearnerParts
from pimbot_rl.learners.lio import LIOLearner
from pimbot_rl.learners.pg import PGLearner

#: ``algorithm.name`` -> its learner class: the one table of learners
LEARNERS: dict[str, type[Learner]] = {"lio": LIOLearner, "pg": PGLearner}


def learner_class(name: str) -> type[Learner]:
    """The learner of ``algorithm.name``; an unknown name raises ``ValueError`` naming the known ones.

    Examples:
        >>> learner_class("pg").__name__
        'PGLearner'
    """
    try:
        return LEARNERS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; accepted: {', '.join(LEARNERS)}") from None


__all__ = ["LEARNERS", "Collect", "LIOLearner", "Learner", "LearnerParts", "PGLearner", "learner_class"]
