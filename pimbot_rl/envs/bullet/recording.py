"""Film a robot room: roll out one episode and write the frames of one room to a GIF or MP4."""

from __future__ import annotations

import functools
import importlib.util
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from pimbot_rl import keys
from pimbot_rl.envs.bullet.env import BulletEscapeRoomEnv


def record_episode(
    env: EnvBase,
    policy_or_actions: Callable[[TensorDictBase], TensorDictBase] | Sequence[Any],
    path: str | Path,
    *,
    room: int = 0,
    fps: int = 10,
    frame_every: int = 3,
    width: int = 320,
    height: int = 240,
) -> Path:
    """Roll out one episode and write the frames of room ``room`` to a GIF or MP4.

    Args:
        env: a :class:`BulletEscapeRoomEnv`, or a ``TransformedEnv`` around one (it is
            reset first; actions go through its transforms).
        policy_or_actions: a TorchRL policy (a callable writing ``("agents", "action")``
            into the tensordict it gets) or a sequence of joint actions, each broadcastable
            to ``[*B, N]``. The episode ends when room ``room`` is done or the actions run out.
        path: ``*.gif``, or ``*.mp4`` when an imageio ffmpeg backend is installed (otherwise
            a GIF is written next to it, with a warning).

    Keyword Args:
        room: flat index of the room to film.
        fps: frames per second of the file.
        frame_every: one frame every this many control ticks while the robots drive.
        width: frame width in pixels.
        height: frame height in pixels.

    Returns:
        The path written.

    Examples:
        >>> import tempfile, pathlib
        >>> env = BulletEscapeRoomEnv(2, 1)
        >>> out = record_episode(env, [[0, 2]], pathlib.Path(tempfile.mkdtemp()) / "ep.gif")
        >>> out.suffix, out.stat().st_size > 0
        ('.gif', True)
    """
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"path must end in .gif or .mp4, got {path.name!r}")
    if path.suffix.lower() == ".mp4" and not has_ffmpeg():
        warnings.warn("no imageio ffmpeg backend installed; writing a GIF instead", stacklevel=2)
        path = path.with_suffix(".gif")
    base = getattr(env, "base_env", env)
    if not isinstance(base, BulletEscapeRoomEnv):
        raise TypeError(f"record_episode needs a BulletEscapeRoomEnv, got {type(base).__name__}")
    core = base.core
    frames: list[np.ndarray] = []
    grab = functools.partial(core.render, room, width, height)
    td = env.reset()
    frames.append(grab())
    actions = None if callable(policy_or_actions) else list(policy_or_actions)
    n_steps = base.max_steps if actions is None else min(base.max_steps, len(actions))
    old_hook, old_every = core.frame_hook, core.frame_every
    core.frame_hook, core.frame_every = (lambda: frames.append(grab())), frame_every
    try:
        for k in range(n_steps):
            if actions is None:
                td = policy_or_actions(td)
            else:
                act = torch.as_tensor(actions[k], dtype=torch.int64, device=env.device)
                td.set(keys.ACTION, act.expand(*env.batch_size, base.n_agents).clone())
            td = env.step(td)
            frames.append(grab())
            done = td.get(("next", keys.DONE)).reshape(-1)
            if bool(done[room]):
                break
            td = step_mdp(td)
    finally:
        core.frame_hook, core.frame_every = old_hook, old_every
    frames.extend([frames[-1]] * max(1, fps // 2))  # hold the last frame a moment
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return path


def has_ffmpeg() -> bool:
    """Whether imageio can write MP4 here (an ``imageio-ffmpeg`` or ``av`` backend is installed)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None or (
        importlib.util.find_spec("av") is not None
    )
