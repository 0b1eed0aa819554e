"""Statistics of the report: interquartile means, bootstrap intervals and the paired sign test.

The final values follow Agarwal et al., "Deep RL at the edge of the statistical precipice"
(NeurIPS 2021) and their ``rliable`` library: the interquartile mean (IQM) over runs with a
95 % percentile interval from a *stratified* bootstrap (runs are resampled with replacement
within each task, never across tasks). We compute them here with numpy because ``rliable``
1.2.0 cannot be imported next to this project's dependencies: it requires ``arch < 8``, and
``arch`` 7.x fails at import under pandas 3 (``deprecate_kwarg``), while ``arch`` 8 no longer
accepts the ``random_state=None`` that ``rliable``'s ``StratifiedBootstrap`` passes. The
definitions are the same: :func:`iqm` is ``scipy.stats.trim_mean(x, 0.25)`` on the flattened
scores (``rliable.metrics.aggregate_iqm``) and :func:`bootstrap_ci` is a percentile interval of
the statistic over bootstrap resamples (``rliable.library.get_interval_estimates``).

Convergence episodes are *censored*: a seed that never converged has no episode. Here it counts
as converging at ``+inf`` (later than every seed that did), so a median over all seeds is
finite only if more than half of them converged, and a bootstrap bound can be ``inf`` ("not
reached within the run"). :func:`sign_test` compares two methods seed by seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

#: bootstrap resamples of the report (rliable's default is 50 000). With 10 000, the Monte-Carlo
#: error of a 95 % bound is about 2.5 % of the seeds' standard deviation (measured: IQM of 10
#: normal seeds, sd of the lower bound over 20 resampling seeds), at a fifth of the cost.
REPS = 10_000
CONFIDENCE = 0.95


def iqm(x: np.ndarray | Sequence[float], axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: the mean of the middle 50 % of the values.

    As ``scipy.stats.trim_mean(x, 0.25)`` (and ``rliable.metrics.aggregate_iqm``):
    ``int(0.25 · n)`` values are cut from each end of the sorted values, the rest is averaged.
    ``axis=None`` takes every value of ``x``.

    Examples:
        >>> iqm([1, 2, 3, 4, 5, 6, 7, 100])  # cuts 1, 2 and 7, 100
        4.5
        >>> iqm([[1.0, 2.0, 3.0, 40.0], [5.0, 6.0, 7.0, 80.0]], axis=-1).tolist()
        [2.5, 6.5]
    """
    a = np.asarray(x, dtype=float)
    if axis is None:
        a, axis = a.reshape(-1), -1
    a = np.moveaxis(a, axis, -1)
    n = a.shape[-1]
    if n == 0:
        raise ValueError("iqm of an empty array")
    cut = int(0.25 * n)
    middle = np.sort(a, axis=-1)[..., cut : n - cut]
    out = middle.mean(axis=-1)
    return float(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class Interval:
    """A point estimate with its bootstrap interval."""

    value: float
    low: float
    high: float
    n: int
    """number of runs (seeds) it was computed from"""

    def contains(self, level: float) -> bool:
        """True if ``level`` lies inside the interval (bounds included)."""
        return self.low <= level <= self.high

    def fmt(self, digits: int = 2, scale: float = 1.0, unit: str = "") -> str:
        """``"0.95 [0.90, 1.00]"``; an infinite value reads ``"∞"`` (never reached)."""

        def f(v: float) -> str:
            if math.isnan(v):
                return "n/a"
            if math.isinf(v):
                return "∞"
            return f"{v / scale:.{digits}f}{unit}"

        return f"{f(self.value)} [{f(self.low)}, {f(self.high)}]"


def bootstrap_ci(
    strata: np.ndarray | Sequence[Sequence[float]],
    statistic: Callable[[np.ndarray], np.ndarray] = iqm,
    *,
    reps: int = REPS,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> Interval:
    """Stratified-bootstrap percentile interval of ``statistic`` over all strata together.

    Args:
        strata: the runs of each stratum (task): a 1-D array is one stratum; a 2-D array
            ``[runs, tasks]`` (rliable's layout) or a list of 1-D arrays has one stratum per
            task, possibly of different sizes. Each resample draws, in every stratum
            independently, as many runs as it has, with replacement.
        statistic: called as ``statistic(x, axis=-1)`` on ``[reps, n]`` (the concatenated
            resampled runs), returns ``[reps]``: :func:`iqm` (default), ``np.mean``,
            ``np.median``, ...
        reps: bootstrap resamples.
        confidence: coverage of the two-sided interval.
        seed: of the resampling generator (the report is deterministic).

    Returns:
        :class:`Interval` with the statistic of the data and the ``(1 ± confidence)/2``
        empirical quantiles of the bootstrap statistics (order statistics, so that ``inf``
        values stay ``inf`` instead of turning into NaN by interpolation).

    Examples:
        >>> ci = bootstrap_ci([1.0, 2.0, 3.0, 4.0], np.mean, reps=2000)
        >>> ci.value, ci.low >= 1.0, ci.high <= 4.0
        (2.5, True, True)
    """
    if isinstance(strata, np.ndarray) and strata.ndim == 2:
        groups = [strata[:, j] for j in range(strata.shape[1])]
    elif isinstance(strata, np.ndarray) or (len(strata) > 0 and np.ndim(strata[0]) == 0):
        groups = [np.asarray(strata, dtype=float).reshape(-1)]
    else:
        groups = [np.asarray(g, dtype=float).reshape(-1) for g in strata]
    groups = [np.asarray(g, dtype=float) for g in groups if len(g)]
    if not groups:
        raise ValueError("bootstrap of no data")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    rng = np.random.default_rng(seed)
    data = np.concatenate(groups)
    samples = np.concatenate([g[rng.integers(0, len(g), size=(reps, len(g)))] for g in groups], axis=1)
    stats = np.asarray(statistic(samples, axis=-1), dtype=float).reshape(reps)
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(stats, [alpha, 1.0 - alpha], method="inverted_cdf")
    value = np.asarray(statistic(data[None], axis=-1), dtype=float).reshape(-1)[0]
    return Interval(float(value), float(low), float(high), len(data))


def iqm_ci(values: Sequence[float], **kw) -> Interval:
    """IQM over seeds with its stratified-bootstrap interval (one stratum: the seeds of one cell)."""
    return bootstrap_ci(np.asarray(values, dtype=float), iqm, **kw)


def censored(episodes: Sequence[float | None]) -> np.ndarray:
    """Convergence episodes with ``None`` (never converged) as ``+inf``."""
    return np.array([math.inf if e is None else float(e) for e in episodes], dtype=float)


def median_ci(episodes: Sequence[float | None], **kw) -> Interval:
    """Median over *all* seeds (unconverged = ``+inf``) with a bootstrap interval.

    Examples:
        >>> median_ci([1000, 2000, None]).value
        2000.0
        >>> median_ci([1000, None, None]).value
        inf
    """
    return bootstrap_ci(censored(episodes), np.median, **kw)


@dataclass(frozen=True)
class SignTest:
    """Paired comparison of two methods seed by seed: is ``a`` sooner (smaller) than ``b``?"""

    sooner: int
    """seeds where a < b"""
    later: int
    """seeds where a > b"""
    ties: int
    """seeds where a == b (also: neither converged); left out of the test"""
    p_value: float
    """exact two-sided sign-test p-value over the ``sooner + later`` untied seeds (1 if none)"""
    median_difference: float
    """median over the paired seeds of b − a (episodes a is sooner by; ``inf`` where only a converged)"""

    @property
    def n(self) -> int:
        """The number of paired seeds (ties included)."""
        return self.sooner + self.later + self.ties

    def fmt(self) -> str:
        """The comparison in words, as the report states it."""
        return (
            f"sooner in {self.sooner}/{self.n} paired seeds ({self.later} later, {self.ties} tied; "
            f"exact two-sided sign test p = {self.p_value:.3g})"
        )


def sign_test_p(k: int, n: int) -> float:
    """Exact two-sided sign-test p-value: ``k`` successes in ``n`` fair coin flips.

    ``p = min(1, 2 · Σ_{i ≤ min(k, n-k)} C(n, i) / 2^n)``; ``n = 0`` gives 1.

    Examples:
        >>> sign_test_p(10, 10)  # 2 / 2^10
        0.001953125
        >>> sign_test_p(5, 10)
        1.0
    """
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 1.0
    m = min(k, n - k)
    tail = sum(math.comb(n, i) for i in range(m + 1))
    return min(1.0, 2.0 * tail / 2.0**n)


def sign_test(a: dict[int, float | None], b: dict[int, float | None]) -> SignTest:
    """Sign test of "``a`` converges sooner than ``b``" over the seeds both have.

    ``a`` and ``b`` map seed → convergence episode (``None``: never converged, counted as
    ``+inf``). A seed where both values are equal — the same evaluation episode, or neither
    converged — is a tie: it carries no sign and is left out of the test (the usual treatment;
    it is still counted and reported).

    Examples:
        >>> t = sign_test({0: 100, 1: 200, 2: None}, {0: 300, 1: 200, 2: None})
        >>> t.sooner, t.later, t.ties, t.p_value
        (1, 0, 2, 1.0)
    """
    seeds = sorted(set(a) & set(b))
    ea, eb = censored([a[s] for s in seeds]), censored([b[s] for s in seeds])
    sooner, later = int((ea < eb).sum()), int((ea > eb).sum())
    ties = len(seeds) - sooner - later
    with np.errstate(invalid="ignore"):
        diff = np.where(ea == eb, 0.0, eb - ea)  # inf - inf is a tie (0), not NaN
    med = float(np.median(diff)) if len(diff) else math.nan
    return SignTest(sooner, later, ties, sign_test_p(sooner, sooner + later), med)
