"""Build a game core or a TorchRL env from its kind and arguments (used by configs and the CLI)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from pimbot_rl.envs.common import GameCore, SocialDilemmaEnv
from pimbot_rl.envs.escape_room import EscapeRoomCore, EscapeRoomEnv
from pimbot_rl.envs.games import KIND_GAMES
from pimbot_rl.envs.ipd import IPDCore, IteratedPrisonersDilemmaEnv

#: the env kinds (one list: :data:`pimbot_rl.envs.games.KIND_GAMES`)
KINDS = tuple(KIND_GAMES)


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
    if kind == "escape_room":
        return EscapeRoomCore(n_agents, min_at_lever, max_steps, randomize, **options)
    if kind == "ipd":
        return IPDCore(max_steps, **options)
    if kind == "bullet_escape_room":
        from pimbot_rl.envs.bullet_room import BulletEscapeRoomCore

        return BulletEscapeRoomCore(n_agents, min_at_lever, max_steps, randomize, **options)
    raise ValueError(f"unknown env kind {kind!r}; accepted: {', '.join(KINDS)}")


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
    if kind == "escape_room":
        return EscapeRoomEnv(n_agents, min_at_lever, max_steps, randomize, batch_size, device, **options)
    if kind == "ipd":
        return IteratedPrisonersDilemmaEnv(max_steps, batch_size, device, **options)
    if kind == "bullet_escape_room":
        from pimbot_rl.envs.bullet_room import BulletEscapeRoomEnv

        return BulletEscapeRoomEnv(
            n_agents, min_at_lever, max_steps, randomize, batch_size, device, **options
        )
    raise ValueError(f"unknown env kind {kind!r}; accepted: {', '.join(KINDS)}")
