"""A counter-based random number generator with one independent stream per seed (leaf module).

With vectorised seeds, drawing all random numbers of an iteration from one
``torch.Generator`` would make seed ``s``'s run depend on which other seeds share its batch.
:class:`SeedStreams` instead hashes ``(seed, draw counter, element index)`` with a 32-bit
integer mixer (the "lowbias32" finaliser), so:

* seed ``s`` draws exactly the same numbers whether it runs alone or among 99 other seeds;
* the whole state is one integer (the draw counter), so checkpoints resume bit-identically;
* one draw for all seeds is a handful of vectorised integer ops (no Python loop over seeds).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

_M32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9


def _mix32(x: torch.Tensor) -> torch.Tensor:
    """lowbias32 (Wellons): a bijective 32-bit hash, computed in int64 with masking."""
    x = x & _M32
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _M32
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _M32
    x = x ^ (x >> 16)
    return x


def _mix_int(x: int) -> int:
    x &= _M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    x ^= x >> 16
    return x


class SeedStreams:
    """Independent uniform streams, one per seed, advanced together.

    Args:
        seeds: the seed of every stream (any Python ints; order = the seed batch dim).
        device: where draws are produced.

    Examples:
        >>> a = SeedStreams([0, 1, 2]).uniform((4,))
        >>> b = SeedStreams([1]).uniform((4,))
        >>> bool((a[1] == b[0]).all())  # seed 1 is the same stream alone or in a batch
        True
    """

    def __init__(self, seeds: Sequence[int], device: torch.device | str = "cpu") -> None:
        if len(seeds) == 0:
            raise ValueError("SeedStreams needs at least one seed")
        self.seeds = [int(s) for s in seeds]
        self.device = torch.device(device)
        keys = [_mix_int(_mix_int(s & _M32) ^ _mix_int((s >> 32) & _M32) ^ 0x5BD1E995) for s in self.seeds]
        self._keys = torch.tensor(keys, dtype=torch.int64, device=self.device)
        self.counter = 0
        self._index_cache: dict[int, torch.Tensor] = {}
        self.block = 64
        self._block: torch.Tensor | None = None
        self._block_start = 0
        self._block_n = 0

    @property
    def n_streams(self) -> int:
        """The number of streams, one per seed."""
        return len(self.seeds)

    def _index(self, n: int) -> torch.Tensor:
        idx = self._index_cache.get(n)
        if idx is None:
            idx = torch.arange(n, dtype=torch.int64, device=self.device) * _GOLDEN
            self._index_cache[n] = idx
        return idx

    def uniform(self, shape: Sequence[int], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``[n_seeds, *shape]`` uniforms in ``[0, 1)`` (24 random bits); advances the counter.

        Draw ``c`` of seed ``s`` is a pure function of ``(s, c, element index)``; draws of one
        shape are produced in blocks of :attr:`block` calls, which changes no value.
        """
        shape = tuple(int(s) for s in shape)
        n = math.prod(shape)
        c = self.counter
        self.counter += 1
        if (
            self._block is None
            or self._block_n != n
            or not (self._block_start <= c < self._block_start + self.block)
        ):
            self._block = self._make_block(c, n)
            self._block_start, self._block_n = c, n
        u = self._block[:, c - self._block_start]
        return u.to(dtype).view(self.n_streams, *shape)

    def _make_block(self, start: int, n: int) -> torch.Tensor:
        calls = torch.arange(start, start + self.block, dtype=torch.int64, device=self.device)
        base = _mix32(self._keys.unsqueeze(-1) ^ _mix32(calls * 0x27D4EB2F + 0x165667B1))  # [S, K]
        h = _mix32(base.unsqueeze(-1) + self._index(n))  # [S, K, n]
        return (h >> 8).to(torch.float32) * (1.0 / 16777216.0)

    def state_dict(self) -> dict:
        """The seeds and the draw counter, all a checkpoint needs to continue the streams."""
        return {"seeds": list(self.seeds), "counter": int(self.counter)}

    def load_state_dict(self, state: dict) -> None:
        """Continue from a :meth:`state_dict`; seeds other than this object's raise ``ValueError``."""
        if list(state["seeds"]) != self.seeds:
            raise ValueError(f"checkpoint seeds {state['seeds']} differ from this run's seeds {self.seeds}")
        self.counter = int(state["counter"])


def sample_categorical(probs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Inverse-CDF sampling: ``probs [..., A]`` with uniforms ``u [...]`` -> int64 ``[...]``."""
    cdf = probs.cumsum(-1)
    idx = (u.unsqueeze(-1) >= cdf).sum(-1)
    return idx.clamp_(max=probs.shape[-1] - 1)
