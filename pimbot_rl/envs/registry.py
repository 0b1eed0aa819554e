"""Build a game core or a TorchRL env from its kind and arguments (used by configs and the CLI)."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from typing import Any

import torch

from pimbot_rl.envs.common import GameCore, SocialDilemmaEnv
from pimbot_rl.envs.escape_room import EscapeRoomCore, EscapeRoomEnv
from pimbot_rl.envs.games import KIND_GAMES
from pimbot_rl.envs.ipd import IPDCore, IteratedPrisonersDilemmaEnv

#: the env kinds (one list: :data:`pimbot_rl.envs.games.KIND_GAMES`)
KINDS = tuple(KIND_GAMES)


def _bullet_room() -> tuple[type[GameCore], type[SocialDilemmaEnv]]:
    # imported on first use: the robot room needs pybullet, the other kinds must not
    from pimbot_rl.envs.bullet import BulletEscapeRoomCore, BulletEscapeRoomEnv

    return BulletEscapeRoomCore, BulletEscapeRoomEnv


#: env kind -> (its core class, its env class): the one dispatch of make_core and make_env, with
#: the kinds of :data:`~pimbot_rl.envs.games.KIND_GAMES` (tests/envs checks that they agree)
_CLASSES: dict[str, Callable[[], tuple[type[GameCore], type[SocialDilemmaEnv]]]] = {
    "escape_room": lambda: (EscapeRoomCore, EscapeRoomEnv),
    "ipd": lambda: (IPDCore, IteratedPrisonersDilemmaEnv),
    "bullet_escape_room": _bullet_room,
}


def _classes_and_args(
    kind: str, n_agents: int, min_at_lever: int, max_steps: int, randomize: bool
) -> tuple[type[GameCore], type[SocialDilemmaEnv], tuple]:
    """The classes of ``kind`` and the positional arguments its game takes."""
    if kind not in _CLASSES:
        raise ValueError(f"unknown env kind {kind!r}; accepted: {', '.join(KINDS)}")
    core_class, env_class = _CLASSES[kind]()
    # a game with a lever is ER(N, M); a game with fixed players (the IPD) takes only its length
    if KIND_GAMES[kind].has_lever:
        return core_class, env_class, (n_agents, min_at_lever, max_steps, randomize)
    return core_class, env_class, (max_steps,)


def option_defaults(kind: str) -> dict[str, Any]:
    """The options ``kind``'s core takes (its keyword-only arguments) and their defaults.

    Examples:
        >>> option_defaults("escape_room")
        {}
    """
    if kind not in _CLASSES:
        raise ValueError(f"unknown env kind {kind!r}; accepted: {', '.join(KINDS)}")
    core_class, _ = _CLASSES[kind]()
    parameters = inspect.signature(core_class.__init__).parameters.values()
    return {p.name: p.default for p in parameters if p.kind is p.KEYWORD_ONLY and p.default is not p.empty}


def make_core(
    kind: str,
    *,
    n_agents: int = 2,
    min_at_lever: int = 1,
    max_steps: int = 5,
    randomize: bool = False,
    options: dict[str, Any] | None = None,
) -> GameCore:
    """The :class:`GameCore` of a game kind.

    Examples:
        >>> make_core("escape_room", n_agents=4, min_at_lever=2).obs_dim
        15
    """
    options = dict(options or {})
    core_class, _, args = _classes_and_args(kind, n_agents, min_at_lever, max_steps, randomize)
    return core_class(*args, **options)


def make_env(
    kind: str,
    *,
    batch_size: Sequence[int] | torch.Size | int = (),
    device: torch.device | str = "cpu",
    n_agents: int = 2,
    min_at_lever: int = 1,
    max_steps: int = 5,
    randomize: bool = False,
    options: dict[str, Any] | None = None,
) -> SocialDilemmaEnv:
    """The TorchRL env of a game kind.

    Examples:
        >>> make_env("ipd", batch_size=(3,)).batch_size
        torch.Size([3])
    """
    options = dict(options or {})
    _, env_class, args = _classes_and_args(kind, n_agents, min_at_lever, max_steps, randomize)
    return env_class(*args, batch_size, device, **options)
