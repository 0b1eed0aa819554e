"""The episodes of a batch, laid out as a loss reads them: one episode per row, from its reset.

pimbot_rl's trainer records one episode per row and says which steps are real (``"valid"``).
A TorchRL collector's batch does not: a row of ``[*B, T]`` holds several episodes one after
another (the env resets itself), its first episode may have started in the previous batch, and
its last may go on in the next one. :func:`align_episodes` lays such a batch out as
``[*P, E, T_ep]``: every complete episode of a parameter slice ``P`` (a seed of vectorised
policies; there is one slice for an ordinary policy) in its own row, each step at its position
in its episode (``step_count``), with ``"valid"`` marking the real steps:

* an episode that started before the batch keeps its steps at their positions (the steps it
  had before the batch are not there, and stay invalid);
* an episode the batch cuts off (no ``done`` by the batch's end) cannot be used by a loss
  without a critic (its reward-to-go needs the steps after the batch): with
  ``incomplete="drop"`` (the default) its steps are left out and counted in the returned
  :class:`EpisodeLayout`, with ``incomplete="error"`` it is an error;
* every parameter slice must hold as many complete episodes, since a loss averages over them
  (vectorised seeds whose rows held different numbers are an error that says so), unless the
  reader averages over valid episodes itself (``ragged=True``: the metrics).

:func:`first_episode` marks the steps of each row's first episode, which is what the trainer
records: a script that wants exactly the trainer's data from ``env.rollout`` sets it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from pimbot_rl import keys

#: the key of the ``[*B, T]`` mask of real steps in a batch laid out one episode per row
VALID = "valid"

INCOMPLETE = ("drop", "error")


@dataclass(frozen=True)
class EpisodeLayout:
    """What :func:`align_episodes` found: complete episodes kept, steps kept, steps of cut-off episodes left out."""

    episodes: int
    frames: int
    frames_dropped: int


def _row_view(td: TensorDictBase, n_param_dims: int) -> tuple[int, int, int]:
    """``(P, R, T)``: parameter slices, rows per slice, steps per row of a ``[*P, *B, T]`` batch."""
    shape = tuple(td.batch_size)
    if len(shape) < n_param_dims + 1:
        raise ValueError(
            f"a batch of shape {list(shape)} has no time dim after its {n_param_dims} parameter dim(s); "
            "expected [*P, *B, T] (time last, as env.rollout and TorchRL's collectors write it)"
        )
    p = int(torch.Size(shape[:n_param_dims]).numel())
    return p, int(torch.Size(shape[n_param_dims:-1]).numel()), shape[-1]


def first_episode(td: TensorDictBase, done_key=keys.DONE) -> TensorDictBase:
    """Set ``td["valid"]`` to the steps of each row's first episode (the trainer's layout); returns ``td``.

    Examples:
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> from pimbot_rl.modules import PolicyNet, make_actor
        >>> td = EscapeRoomEnv(2, 1, batch_size=(3,)).rollout(8, make_actor(PolicyNet(7, 3, 2)), break_when_any_done=False)
        >>> first_episode(td)["valid"].shape
        torch.Size([3, 8])
    """
    done = td.get(("next", done_key)).squeeze(-1).to(torch.int64)
    td.set(VALID, (torch.cumsum(done, -1) - done) == 0)
    return td


def needs_alignment(td: TensorDictBase, done_key=keys.DONE, step_key=keys.STEP_COUNT) -> bool:
    """Whether a batch without ``"valid"`` holds anything but one episode per row, from its reset, to its end.

    That is: a row holds a step after a ``done`` (a second episode), starts mid-episode
    (``step_count`` > 0 at its first step), or ends without a ``done`` (an episode cut off).
    """
    done = td.get(("next", done_key)).squeeze(-1)
    if bool(done[..., :-1].any()) or not bool(done[..., -1].all()):
        return True
    step = td.get(step_key, None)
    return step is not None and bool((step[..., 0, :] > 0).any())


def align_episodes(
    td: TensorDictBase,
    n_param_dims: int = 0,
    *,
    incomplete: str = "drop",
    ragged: bool = False,
    done_key=keys.DONE,
    step_key=keys.STEP_COUNT,
) -> tuple[TensorDictBase, EpisodeLayout]:
    """Lay a ``[*P, *B, T]`` batch out as ``[*P, E, T_ep]``: each complete episode of a slice in its own row.

    Args:
        td: a batch with time last: ``env.rollout``'s, a collector's (any layout of rows).
        n_param_dims: leading dims that are parameter slices (vectorised seeds); each keeps its
            own episodes. 0 for an ordinary policy: every row's episodes are pooled.

    Keyword Args:
        incomplete: what to do with the steps of episodes the batch cuts off (no ``done`` by
            its end): ``"drop"`` them (counted in the layout), or ``"error"``.
        ragged: let slices hold different numbers of episodes: the shorter ones are padded with
            episodes without a valid step (for a reader that averages over valid episodes, as
            :func:`~pimbot_rl.trainers.metrics.episode_metrics` does; a loss does not).
        done_key: the done flag, read under ``"next"``.
        step_key: the step count of each observation (0 at a reset); without it every row is
            taken to start at a reset.

    Returns ``(aligned, layout)``; ``aligned["valid"]`` marks the real steps.

    Raises:
        ValueError: no complete episode; an episode cut off with ``incomplete="error"``; slices
            with different numbers of complete episodes.

    Examples:
        >>> from pimbot_rl.envs import EscapeRoomEnv
        >>> from pimbot_rl.modules import PolicyNet, make_actor
        >>> env = EscapeRoomEnv(2, 1, batch_size=(4,))
        >>> td = env.rollout(23, make_actor(PolicyNet(7, 3, 2)), break_when_any_done=False)
        >>> aligned, layout = align_episodes(td)
        >>> aligned["valid"].sum().item() == layout.frames, aligned.batch_size[-1] <= 5
        (True, True)
    """
    if incomplete not in INCOMPLETE:
        raise ValueError(f"incomplete must be one of {', '.join(INCOMPLETE)}, got {incomplete!r}")
    p, r, t = _row_view(td, n_param_dims)
    lead = tuple(td.batch_size[:n_param_dims])
    flat = td.reshape(p, r, t)
    done = flat.get(("next", done_key)).reshape(p, r, t).bool()
    d = done.to(torch.int64)
    segment = torch.cumsum(d, -1) - d  # [P, R, T]: dones before each step = its episode in the row
    n_done = d.sum(-1)  # [P, R]: complete episodes of each row
    complete = segment < n_done.unsqueeze(-1)
    cut = int((~complete).sum())
    if cut and incomplete == "error":
        rows = int((~complete).any(-1).sum())
        raise ValueError(
            f"{rows} row(s) of the batch end inside an episode ({cut} steps): their reward-to-go needs "
            "the steps after the batch; pass incomplete_episodes='drop' to leave those steps out, or "
            "collect whole episodes"
        )
    per_slice = n_done.sum(-1)  # [P]
    if int(per_slice.max()) == 0:
        raise ValueError(
            "the batch holds no complete episode (no row has a done): a loss without a critic needs "
            "whole episodes; collect more steps per row"
        )
    if not ragged and bool((per_slice != per_slice[0]).any()):
        raise ValueError(
            f"the {p} parameter slices (vectorised seeds) hold different numbers of complete episodes "
            f"({sorted(set(per_slice.tolist()))}): a loss averages over each slice's episodes, and they "
            "would weigh differently. To learn from the first episode of every row (the trainer's "
            "layout, env.rollout(T) with T the episode length) say so: first_episode(td) "
            "(pimbot_rl.objectives.episodes); or use one policy (param_shape=()), whose episodes pool"
        )
    n_ep = int(per_slice.max())
    step = flat.get(step_key, None)
    if step is not None:
        position = step.reshape(p, r, t).to(torch.int64)
    else:  # every row starts at a reset: the position is the steps since the last done
        index = torch.arange(t, device=done.device).expand(p, r, t)
        last_reset = torch.where(torch.roll(done, 1, -1), index, 0)
        last_reset[..., 0] = 0
        position = index - torch.cummax(last_reset, -1).values
    offset = torch.cumsum(n_done, -1) - n_done  # [P, R]: episodes of the slice before each row
    episode = offset.unsqueeze(-1) + segment  # [P, R, T]: the step's episode in its slice
    sl, row, k = torch.nonzero(complete, as_tuple=True)
    ep, pos = episode[sl, row, k], position[sl, row, k]
    t_ep = int(pos.max()) + 1

    def lay_out(v: torch.Tensor) -> torch.Tensor:
        out = v.new_zeros((p, n_ep, t_ep, *v.shape[3:]))
        out[sl, ep, pos] = v[sl, row, k]
        return out

    aligned = flat.apply(lay_out, batch_size=[p, n_ep, t_ep])
    valid = torch.zeros((p, n_ep, t_ep), dtype=torch.bool, device=done.device)
    valid[sl, ep, pos] = True
    aligned.set(VALID, valid)
    aligned = aligned.reshape(*lead, n_ep, t_ep)
    return aligned, EpisodeLayout(episodes=int(per_slice.sum()), frames=int(sl.numel()), frames_dropped=cut)
