"""Film a robot room: roll out one episode and write the frames of one room to a GIF or MP4.

The frames are top-down by default, with the zones' names and every robot's agent index
drawn on them (:func:`label_frame`), so that a viewer can tell who went where.
"""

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
    frame_every: int | None = None,
    width: int = 320,
    height: int = 240,
    top_down: bool = True,
    labels: bool = True,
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
        frame_every: one frame every this many control ticks while the robots drive (default:
            the core's, about one frame per 0.15 s of simulated time).
        width: frame width in pixels.
        height: frame height in pixels.
        top_down: film from straight above (default) or obliquely from the start side.
        labels: write the zones' names and each robot's agent index on the frames.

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
    if labels:

        def grab() -> np.ndarray:
            return label_frame(core, room, core.render(room, width, height, top_down), top_down)

    else:
        grab = functools.partial(core.render, room, width, height, top_down)
    td = env.reset()
    frames.append(grab())
    actions = None if callable(policy_or_actions) else list(policy_or_actions)
    n_steps = base.max_steps if actions is None else min(base.max_steps, len(actions))
    old_hook, old_every = core.frame_hook, core.frame_every
    core.frame_hook = lambda: frames.append(grab())
    core.frame_every = old_every if frame_every is None else frame_every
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


def label_frame(core: Any, room: int, frame: np.ndarray, top_down: bool = True) -> np.ndarray:
    """``frame`` with the zones' names and each robot's agent index written on it.

    ``frame`` is a :meth:`~.core.BulletEscapeRoomCore.render` of ``room``; the indices go
    where the robots are now.
    """
    from PIL import Image, ImageDraw, ImageFont

    height, width = frame.shape[:2]
    world, lay = core.world, core.layout
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    size = max(10, height // 16)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: a fixed-size bitmap font
        font = ImageFont.load_default()
    # zone names on the zones' outer edges (in the room's frame: below a zone in the lanes
    # layout, beside it in the triangle layout, where the rows of slots run along x)
    names = ("lever", "start", "door")
    for z, name in enumerate(names):
        cx, cy = lay.zone_centre[z]
        hx, hy = lay.zone_half[z]
        edge = (cx, cy - hy - 0.06) if hx < hy else (cx, cy + hy + 0.07 if cy > 0 else cy - hy - 0.07)
        (u, v) = world.pixels(room, np.array(edge), width, height, top_down)
        draw.text((u, v), name, fill=(20, 20, 20), font=font, anchor="mm")
    # each robot's agent index on its top plate (robot height ~0.12 m)
    poses = world.local_poses()[room]
    uv = world.pixels(room, poses[:, :2], width, height, top_down, z=0.13)
    for i, (u, v) in enumerate(uv.tolist()):
        draw.text(
            (u, v),
            str(i),
            fill=(255, 255, 255),
            font=font,
            anchor="mm",
            stroke_width=2,
            stroke_fill=(0, 0, 0),
        )
    return np.asarray(image)


def has_ffmpeg() -> bool:
    """Whether imageio can write MP4 here (an ``imageio-ffmpeg`` or ``av`` backend is installed)."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None or (
        importlib.util.find_spec("av") is not None
    )
