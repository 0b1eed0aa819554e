"""Condition groups: a transform written for one condition, applied to its own rows only.

A packed trainer (:mod:`pimbot_rl.trainers.packed`) trains several *condition groups* in one
batch: group ``g`` owns the rows ``[start, stop)`` of the seed dim, and each group has its own
manipulation, defence and adversary. :class:`RowGroup` wraps one ordinary transform so that it
reads and rewrites only its group's rows, and everything else about it (stage, keys, state,
online statistics, random streams) is the wrapped transform's own, exactly as in a run of that
condition alone:

* :meth:`RowGroup.apply_to` / :meth:`RowGroup.replay` slice the group's rows of every tensor,
  let the wrapped transform rewrite them, and put them back between the untouched rows of
  the other groups (``torch.cat``, so gradients flow through both parts);
* :meth:`RowGroup.update` hands the wrapped transform the group's rows of the batch, so a
  defence's statistics have the shape they have when the group trains alone;
* ``state_dict`` / ``load_state_dict`` are the wrapped transform's (a job's checkpoint holds
  the same transform state alone or packed).

The seed (row) dim is the first dim of the data, or the one after the ``keys.LEAD_DIMS``
leading copy dims that the LIO loss adds for its per-giver lookahead copies.

Examples:
    >>> import torch
    >>> from pimbot_rl import keys
    >>> from pimbot_rl.transforms import FakeIncentive
    >>> t = RowGroup(FakeIncentive(0, value=50.0), start=1, stop=2, n_rows=3)
    >>> inc = torch.zeros(3, 2, 2)
    >>> out = t.apply_to({keys.INCENTIVE: inc})[keys.INCENTIVE]
    >>> out[:, 0, 1].tolist()  # only row 1 (the group's seed) sends the fake gift
    [0.0, 50.0, 0.0]
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from pimbot_rl import keys
from pimbot_rl.transforms._base import AgentTransform


class RowGroup(AgentTransform):
    """Apply ``transform`` to the rows ``[start, stop)`` of the seed dim, out of ``n_rows``.

    Args:
        transform: an :class:`~pimbot_rl.transforms.AgentTransform` built for one condition
            (its random streams, if any, are those of the group's seeds: :meth:`set_seeds`).
        start: first row of the group.
        stop: one past its last row.
        n_rows: rows of the whole batch (every tensor handed to the transform has this many
            along its seed dim; anything else is an error that names the key).

    Examples:
        >>> from pimbot_rl.transforms import BypassPolicy
        >>> g = RowGroup(BypassPolicy(0, action=1), start=0, stop=2, n_rows=4)
        >>> g.stage, g.out_keys == BypassPolicy(0, action=1).out_keys, g.rows
        ('act', True, range(0, 2))
    """

    def __init__(self, transform: AgentTransform, *, start: int, stop: int, n_rows: int) -> None:
        if not isinstance(transform, AgentTransform):
            raise TypeError(f"RowGroup wraps an AgentTransform, got {type(transform).__name__}")
        for name, v in (("start", start), ("stop", stop), ("n_rows", n_rows)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name} must be an int, got {v!r}")
        if not 0 <= start < stop <= n_rows:
            raise ValueError(
                f"need 0 <= start < stop <= n_rows, got start={start}, stop={stop}, n_rows={n_rows}"
            )
        super().__init__(transform.agent, in_keys=list(transform.in_keys), out_keys=list(transform.out_keys))
        self.inner = transform
        self.start, self.stop, self.n_rows = int(start), int(stop), int(n_rows)
        # what the act step, the loss and the registry ask of a transform: the wrapped one's answers
        self.stage = transform.stage
        self.adversarial = transform.adversarial
        self.stochastic = transform.stochastic
        self.read_keys = tuple(transform.read_keys)
        #: the keys the wrapped transform reads or writes: the only tensors of its rows it is handed
        self.data_keys = frozenset((*self.in_keys, *self.out_keys, *self.read_keys))
        if self.stage != "act":
            self.in_keys_inv, self.out_keys_inv = [], []

    @property
    def rows(self) -> range:
        """The rows of the seed dim this group owns."""
        return range(self.start, self.stop)

    def __getattr__(self, name: str) -> Any:
        # attributes the registry and the tests read (action, receivers, value, ...) are the
        # wrapped transform's; nn.Module's own lookup (parameters, buffers, submodules) first
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name.startswith("_"):
                raise
            inner = self._modules.get("inner")
            if inner is None:
                raise
            return getattr(inner, name)

    # ------------------------------------------------------------- the maths
    def _row_dim(self, data: dict[NestedKey, Any]) -> int:
        return int(data.get(keys.LEAD_DIMS, 0))

    def _slice(
        self, data: dict[NestedKey, Any], dim: int, needed: frozenset | None = None
    ) -> dict[NestedKey, Any]:
        """The group's rows of the tensors of ``data`` whose key is in ``needed`` (default: :attr:`data_keys`).

        Other tensors are left out (a transform reads only its in-, out- and read keys); other
        values (``keys.LEAD_DIMS``) pass as they are.
        """
        needed = self.data_keys if needed is None else needed
        out: dict[NestedKey, Any] = {}
        for k, v in data.items():
            if isinstance(v, torch.Tensor) and v.dim() > dim:
                if k in needed:
                    out[k] = self._rows(k, v, dim)
            else:
                out[k] = v
        return out

    def _rows(self, key: NestedKey, value: Any, dim: int) -> Any:
        """The group's rows of ``value`` along ``dim`` (a value without that dim passes as it is)."""
        if not (isinstance(value, torch.Tensor) and value.dim() > dim):
            return value
        if value.shape[dim] != self.n_rows:
            raise ValueError(
                f"RowGroup({type(self.inner).__name__}): {key!r} has {value.shape[dim]} rows along "
                f"its seed dim {dim}, expected the batch's {self.n_rows}"
            )
        return value.narrow(dim, self.start, self.stop - self.start)

    def _merge(
        self, data: dict[NestedKey, Any], result: dict[NestedKey, Any], dim: int
    ) -> dict[NestedKey, Any]:
        _check_rows(self, result, dim)
        return _merge_rows(data, [(self.start, self.stop, result, self)], dim, self.n_rows)

    def apply_to(self, data: dict[NestedKey, torch.Tensor]) -> dict[NestedKey, torch.Tensor]:
        """The wrapped transform's ``apply_to`` on the group's rows; the other rows pass through."""
        dim = self._row_dim(data)
        return self._merge(data, self.inner.apply_to(self._slice(data, dim)), dim)

    def replay(
        self, data: dict[NestedKey, torch.Tensor], recorded: torch.Tensor | None
    ) -> dict[NestedKey, torch.Tensor]:
        """The wrapped transform's ``replay`` on the group's rows (and of what they sent)."""
        dim = self._row_dim(data)
        sub_recorded = self._rows("recorded", recorded, dim)
        return self._merge(data, self.inner.replay(self._slice(data, dim), sub_recorded), dim)

    # ------------------------------------------------------------- plumbing
    def bind(self, *, stay_action: int | None = None, n_actions: int | None = None) -> RowGroup:
        """Bind the wrapped transform to the game; returns ``self``."""
        self.inner.bind(stay_action=stay_action, n_actions=n_actions)
        return self

    def set_seeds(self, seeds: Sequence[int]) -> None:
        """The group's own seeds (one stream per row of the group)."""
        if len(seeds) != self.stop - self.start:
            raise ValueError(f"RowGroup: {len(seeds)} seeds for a group of {self.stop - self.start} rows")
        self.inner.set_seeds(seeds)

    def update(self, batch: TensorDictBase) -> None:
        """Update the wrapped transform's statistics from the group's rows of ``batch``."""
        if batch.batch_dims == 0 or batch.shape[0] != self.n_rows:
            raise ValueError(
                f"RowGroup({type(self.inner).__name__}).update: expected a batch with {self.n_rows} "
                f"rows first, got batch size {tuple(batch.shape)}"
            )
        if type(self.inner).update is AgentTransform.update:
            return  # no statistics to update: the group's rows need not be sliced out
        needed = self.inner.update_keys()
        if needed is not None:
            batch = batch.select(*needed, strict=False)
        self.inner.update(batch[self.start : self.stop])

    def set_episode(self, episode: int) -> None:
        """Tell the wrapped transform the training episode."""
        self.inner.set_episode(episode)

    def state_dict(self, *args, **kwargs):
        """The wrapped transform's state, unprefixed (as the job alone saves it)."""
        return self.inner.state_dict(*args, **kwargs)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Load a state of the wrapped transform (as the job alone saved it)."""
        return self.inner.load_state_dict(state_dict, strict=strict, assign=assign)

    def _repr_params(self) -> dict[str, Any]:
        return {"transform": self.inner, "rows": f"{self.start}:{self.stop}", "n_rows": self.n_rows}


def apply_chain(
    transforms: Sequence[Any],
    data: dict[NestedKey, Any],
    *,
    replay: bool = False,
    recorded: torch.Tensor | None = None,
) -> dict[NestedKey, Any]:
    """Apply ``transforms`` in order to ``data`` (``apply_to``, or ``replay`` with ``recorded``).

    The result is that of applying them one after the other. A run of consecutive
    :class:`RowGroup` s whose rows are disjoint or equal (a packed trainer's condition groups)
    is applied group by group instead: each group's rows are sliced out once, its transforms
    rewrite them in order, and the groups' results are put back together with one ``torch.cat``
    per written key, rather than a slice and a ``cat`` of the whole batch per transform. Groups
    of disjoint rows cannot see each other's rows, so the order between them does not matter.

    Examples:
        >>> import torch
        >>> from pimbot_rl import keys
        >>> from pimbot_rl.transforms import FakeIncentive, ScaledIncentive
        >>> chain = [RowGroup(FakeIncentive(0, value=5.0), start=0, stop=1, n_rows=3),
        ...          RowGroup(FakeIncentive(1, value=7.0), start=2, stop=3, n_rows=3),
        ...          RowGroup(ScaledIncentive(0), start=0, stop=1, n_rows=3)]
        >>> data = {keys.INCENTIVE: torch.zeros(3, 2, 2), keys.ACTION: torch.zeros(3, 2, dtype=torch.long)}
        >>> out = apply_chain(chain, data)[keys.INCENTIVE]
        >>> one_by_one = data
        >>> for t in chain:
        ...     one_by_one = t.apply_to(one_by_one)
        >>> torch.equal(out, one_by_one[keys.INCENTIVE]), out[:, 0, 1].tolist(), out[:, 1, 0].tolist()
        (True, [10.0, 0.0, 0.0], [0.0, 0.0, 7.0])
    """
    out = data
    i = 0
    while i < len(transforms):
        j = i
        while j < len(transforms) and isinstance(transforms[j], RowGroup):
            j += 1
        if j - i >= 2 and _groupable(transforms[i:j]):
            out = _apply_groups(transforms[i:j], out, replay, recorded)
            i = j
            continue
        t = transforms[i]
        out = t.replay(out, recorded) if replay and hasattr(t, "replay") else t.apply_to(out)
        i += 1
    return out


def _groupable(run: Sequence[RowGroup]) -> bool:
    """Whether the row ranges of ``run`` are pairwise equal or disjoint, in one batch."""
    if len({g.n_rows for g in run}) != 1:
        return False
    spans = sorted({(g.start, g.stop) for g in run})
    return all(a[1] <= b[0] for a, b in itertools.pairwise(spans))


def _apply_groups(
    run: Sequence[RowGroup], data: dict[NestedKey, Any], replay: bool, recorded: torch.Tensor | None
) -> dict[NestedKey, Any]:
    first = run[0]
    dim, n_rows = first._row_dim(data), first.n_rows
    members: dict[tuple[int, int], list[RowGroup]] = {}
    for g in run:
        members.setdefault((g.start, g.stop), []).append(g)
    # the first transform of several groups, when it is row-wise with equal settings (e.g. the
    # same fake incentive in the runs of three defences), is applied once to the whole batch
    first_done: dict[tuple[int, int], dict[NestedKey, Any]] = {}
    shared: dict[tuple, list[tuple[int, int]]] = {}
    for span, groups in members.items():
        key = _row_wise_key(groups[0].inner)
        if key is not None:
            shared.setdefault(key, []).append(span)
    # the tensors a span's transforms read or write (all that is sliced out of its rows)
    needed = {span: frozenset().union(*(g.data_keys for g in groups)) for span, groups in members.items()}
    for spans in shared.values():
        if len(spans) < 2:
            continue
        inner = members[spans[0]][0].inner
        whole = inner.replay(data, recorded) if replay and hasattr(inner, "replay") else inner.apply_to(data)
        for span in spans:
            first_done[span] = members[span][0]._slice(whole, dim, needed[span])
    results: list[tuple[Any, ...]] = []
    for span, groups in members.items():
        if span in first_done:
            sub = first_done[span]
            groups = groups[1:]
        else:
            sub = groups[0]._slice(data, dim, needed[span])
        sub_recorded = groups[0]._rows("recorded", recorded, dim) if replay and groups else None
        for g in groups:
            inner = g.inner
            sub = (
                inner.replay(sub, sub_recorded)
                if replay and hasattr(inner, "replay")
                else inner.apply_to(sub)
            )
            _check_rows(g, sub, dim)
        results.append((*span, sub, *members[span]))
    return _merge_rows(data, sorted(results, key=lambda r: r[0]), dim, n_rows)


def _check_rows(group: RowGroup, result: dict[NestedKey, Any], dim: int) -> None:
    """``group``'s transform must return its group's number of rows of every key it writes."""
    n = group.stop - group.start
    for k in group.out_keys:
        if k in result and result[k].shape[dim] != n:
            raise ValueError(
                f"RowGroup({type(group.inner).__name__}) returned {result[k].shape[dim]} rows of "
                f"{k!r} for a group of {n}"
            )


def _merge_rows(
    data: dict[NestedKey, Any],
    results: Sequence[tuple[Any, ...]],
    dim: int,
    n_rows: int,
) -> dict[NestedKey, Any]:
    """``data`` with the rows ``[start, stop)`` of every key a group wrote replaced by its result.

    ``results``: ``(start, stop, result, *groups)`` in row order, the ``groups`` whose transforms
    produced ``result``; every other row of a written key is ``data``'s (one ``torch.cat``).
    """
    out = dict(data)
    written: dict[NestedKey, list[tuple[int, int, torch.Tensor]]] = {}
    for start, stop, result, *groups in results:
        for k in {k for g in groups for k in g.out_keys}:
            if k not in result:
                continue
            if data.get(k) is None:
                raise KeyError(
                    f"RowGroup({type(groups[0].inner).__name__}) writes {k!r}, which the other groups' "
                    "rows do not have; a grouped transform may only rewrite keys it reads"
                )
            written.setdefault(k, []).append((start, stop, result[k]))
    for k, pieces in written.items():
        full, parts, at = data[k], [], 0
        for start, stop, piece in pieces:
            if start > at:
                parts.append(full.narrow(dim, at, start - at))
            parts.append(piece)
            at = stop
        if at < n_rows:
            parts.append(full.narrow(dim, at, n_rows - at))
        out[k] = torch.cat(parts, dim) if len(parts) > 1 else parts[0]
    return out


def _row_wise_key(t: Any) -> tuple | None:
    """What makes two row-wise transforms the same function of a row (``None``: not row-wise)."""
    if not getattr(t, "row_wise", False):
        return None
    settings = tuple(sorted((k, repr(v)) for k, v in t._repr_params().items()))
    return (type(t), t.agent, t.stage, tuple(t.in_keys), tuple(t.out_keys), tuple(t.read_keys), settings)
