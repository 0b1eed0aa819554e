"""The robot room as a TorchRL environment: :class:`~pimbot_rl.envs.EscapeRoomEnv` on the robots' core."""

from __future__ import annotations

import numpy as np

from pimbot_rl.envs.bullet.core import BulletEscapeRoomCore
from pimbot_rl.envs.escape_room import EscapeRoomEnv


class BulletEscapeRoomEnv(EscapeRoomEnv):
    """Batched ER(N, M) with pybullet robots, as a TorchRL environment (:mod:`pimbot_rl.envs.bullet`).

    Same interface, keys and specs as :class:`~pimbot_rl.envs.EscapeRoomEnv`, plus the
    extras ``("agents", "energy" | "distance" | "blocked")``. ``batch_size=[*B]`` rooms are
    simulated side by side in one private pybullet client (DIRECT mode).

    Args:
        n_agents: N, at least 2.
        min_at_lever: M, with ``1 <= M < N``.
        max_steps: episode limit T (default 5).
        randomize: start every robot in a uniformly random zone.
        batch_size: any batch shape; ``prod(batch_size)`` rooms are simulated.
        device: torch device of the tensordicts (the physics runs on the CPU).

    Keyword Args:
        validate_inputs: check shape, dtype and range of actions and incentives.
        incentives: whether agents can give incentives; ``False`` removes ``("agents", "incentive")``
            from the action spec (one action key, for standard TorchRL learners).
        **physics: options of :class:`BulletEscapeRoomCore` (``layout``, ``time_step``,
            ``max_speed``, ``max_drive_time``, ...).

    Examples:
        >>> import torch
        >>> from pimbot_rl.envs import BulletEscapeRoomEnv
        >>> env = BulletEscapeRoomEnv(2, 1, batch_size=(2,))
        >>> td = env.reset()
        >>> td["agents", "action"] = torch.tensor([[0, 2], [1, 1]])
        >>> td = env.step(td)
        >>> td["next", "agents", "reward"].squeeze(-1).tolist()
        [[-1.0, 10.0], [0.0, 0.0]]
        >>> bool(td["next", "agents", "energy"][0].min() > 0), env.render().shape
        (True, (240, 320, 3))
    """

    core: BulletEscapeRoomCore
    core_class = BulletEscapeRoomCore

    def render(
        self, room: int = 0, width: int = 320, height: int = 240, top_down: bool = False
    ) -> np.ndarray:
        """RGB ``uint8`` frame ``(height, width, 3)`` of room ``room`` (flat index).

        Seen from above (``top_down``) or obliquely from the start side.
        """
        return self.core.render(room, width, height, top_down)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Disconnect the pybullet client, then close the env as TorchRL does."""
        self.core.close()
        super().close(raise_if_closed=raise_if_closed)

    def _repr_options(self) -> str:
        return f"layout={self.core.layout_name!r}, "
