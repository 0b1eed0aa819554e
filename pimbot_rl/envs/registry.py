"""Build a game core or a TorchRL env from its kind and arguments (used by configs and the CLI)."""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from pathlib import Path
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


#: where the env presets are (``pimbot_rl/configs/env/NAME.yaml``, the ``env=NAME`` of the CLI)
PRESET_DIR = Path(__file__).resolve().parents[1] / "configs" / "env"

#: the preset fields that build an env (a preset's ``name`` and ``reference`` do not)
_ENV_FIELDS = ("kind", "n_agents", "min_at_lever", "max_steps", "randomize", "options")


def presets() -> list[str]:
    """The names of the env presets (``make_env(NAME)``, ``pimbot-rl train env=NAME``).

    Examples:
        >>> "er_2_1" in presets() and "ipd" in presets()
        True
    """
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def preset(name: str) -> dict[str, Any]:
    """The env fields of the preset ``name`` (kind, N, M, T, randomize, options).

    Raises:
        ValueError: no such preset (the message lists them).

    Examples:
        >>> preset("er_4_2")["min_at_lever"]
        2
    """
    import yaml

    path = PRESET_DIR / f"{name}.yaml"
    if not isinstance(name, str) or not path.is_file():
        raise ValueError(
            f"unknown env kind {name!r}; accepted: {', '.join(KINDS)}, or a preset: {', '.join(presets())}"
        )
    data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    return {k: data[k] for k in _ENV_FIELDS if k in data}


def make_env(
    kind: str,
    *,
    batch_size: Sequence[int] | torch.Size | int = (),
    device: torch.device | str = "cpu",
    n_agents: int | None = None,
    min_at_lever: int | None = None,
    max_steps: int | None = None,
    randomize: bool | None = None,
    options: dict[str, Any] | None = None,
    **option_overrides: Any,
) -> SocialDilemmaEnv:
    """The TorchRL env of a game kind, or of a preset (``"er_2_1"``, ``"ipd"``, ``"bullet_er_4_2"``, ...).

    A preset gives every field, as ``pimbot-rl train env=NAME`` does; the keyword arguments
    override them (``n_agents``, ``min_at_lever``, ``max_steps``, ``randomize``), and the
    other keywords (or ``options``) are the env's options, merged over the preset's
    (``make_env("bullet_er_2_1", layout="triangle")``). A kind alone takes ER(2,1)'s defaults.

    Raises:
        ValueError: an unknown kind or preset.
        TypeError: an option the env does not take (the message lists those it takes).

    Examples:
        >>> make_env("ipd", batch_size=(3,)).batch_size
        torch.Size([3])
        >>> env = make_env("er_4_2", batch_size=8)
        >>> env.n_agents, env.core.min_at_lever, env.group_map["agents"][-1]
        (4, 2, 'agent_3')
    """
    if kind in _CLASSES:
        fields: dict[str, Any] = {"kind": kind}
    else:
        fields = preset(kind)
    given = {
        "n_agents": n_agents,
        "min_at_lever": min_at_lever,
        "max_steps": max_steps,
        "randomize": randomize,
    }
    fields.update({k: v for k, v in given.items() if v is not None})
    opts = {**dict(fields.get("options") or {}), **dict(options or {}), **option_overrides}
    _, env_class, args = _classes_and_args(
        fields["kind"],
        fields.get("n_agents", 2),
        fields.get("min_at_lever", 1),
        fields.get("max_steps", 5),
        fields.get("randomize", False),
    )
    try:
        return env_class(*args, batch_size, device, **opts)
    except TypeError as err:
        if "unexpected keyword argument" not in str(err):
            raise
        accepted = ", ".join(sorted(option_defaults(fields["kind"]))) or "none"
        raise TypeError(f"{kind}: {err} (the options of {fields['kind']}: {accepted})") from None
