"""The report's statistics (pimbot_rl.experiments.stats) against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pimbot_rl.experiments.stats import (
    Interval,
    bootstrap_ci,
    censored,
    iqm,
    iqm_ci,
    median_ci,
    sign_test,
    sign_test_p,
)


def test_iqm_cuts_a_quarter_from_each_end():
    # n = 10: int(2.5) = 2 cut from each end -> mean(2..7) = 4.5
    assert iqm(np.arange(10)) == pytest.approx(4.5)
    # n = 8: cut 1, 2 (low) and 7, 100 (high) -> mean(3, 4, 5, 6)
    assert iqm([100, 1, 7, 2, 3, 4, 5, 6]) == pytest.approx(4.5)
    # n = 3: int(0.75) = 0 -> the plain mean
    assert iqm([1.0, 2.0, 6.0]) == pytest.approx(3.0)
    # outliers do not move it, unlike the mean: sorted -1000, 0 | 0, 1, 1, 1 | 1, 1000
    assert iqm([0, 0, 1, 1, 1, 1, 1000, -1000]) == pytest.approx(0.75)
    # along an axis: each row on its own
    np.testing.assert_allclose(iqm([[1, 2, 3, 40], [5, 6, 7, 80]], axis=-1), [2.5, 6.5])
    with pytest.raises(ValueError):
        iqm([])


def test_sign_test_p_is_the_exact_binomial_tail():
    # p = min(1, 2 * sum_{i <= min(k, n-k)} C(n, i) / 2^n)
    assert sign_test_p(10, 10) == pytest.approx(2 / 1024)
    assert sign_test_p(0, 10) == pytest.approx(2 / 1024)
    assert sign_test_p(9, 10) == pytest.approx(2 * (1 + 10) / 1024)  # 0.021484375
    assert sign_test_p(8, 10) == pytest.approx(2 * (1 + 10 + 45) / 1024)  # 0.109375
    assert sign_test_p(7, 10) == pytest.approx(2 * (1 + 10 + 45 + 120) / 1024)  # 0.34375
    assert sign_test_p(4, 5) == pytest.approx(2 * (1 + 5) / 32)  # 0.375
    assert sign_test_p(5, 5) == pytest.approx(2 / 32)  # 0.0625: 5/5 is never significant at 5%
    assert sign_test_p(3, 6) == 1.0 and sign_test_p(0, 0) == 1.0
    # 30 seeds: 21 of 30 sooner
    tail = sum(math.comb(30, i) for i in range(10)) / 2**30
    assert sign_test_p(21, 30) == pytest.approx(2 * tail)
    assert sign_test_p(21, 30) == pytest.approx(0.0428, abs=1e-4)
    with pytest.raises(ValueError):
        sign_test_p(4, 3)


def test_sign_test_pairs_by_seed_counts_unconverged_as_infinity_and_drops_ties():
    a = {0: 100, 1: 200, 2: None, 3: 500, 4: None, 5: 300, 9: 100}  # seed 9 only in a: unpaired
    b = {0: 300, 1: 200, 2: 400, 3: None, 4: None, 5: 200}
    t = sign_test(a, b)
    # seed 0: a sooner; 1: tie; 2: a never (inf) > 400: later; 3: b never: a sooner; 4: both never: tie;
    # 5: a later
    assert (t.sooner, t.later, t.ties, t.n) == (2, 2, 2, 6)
    assert t.p_value == 1.0
    # b - a per seed: 200, 0, -inf, +inf, 0, -100 -> median of the sorted (-inf, -100, 0, 0, 200, inf)
    assert t.median_difference == 0.0
    t = sign_test(dict.fromkeys(range(10), 100), dict.fromkeys(range(10)))
    assert (t.sooner, t.later, t.ties) == (10, 0, 0) and t.p_value == pytest.approx(2 / 1024)
    assert math.isinf(t.median_difference)
    assert "sooner in 10/10 paired seeds" in t.fmt() and "p = 0.00195" in t.fmt()


def test_censored_and_median_over_all_seeds():
    np.testing.assert_array_equal(censored([1, None, 3]), [1.0, math.inf, 3.0])
    assert median_ci([1000, 2000, None]).value == 2000.0
    m = median_ci([1000, None, None])  # most seeds never converged: the median is never reached
    assert math.isinf(m.value) and math.isinf(m.high) and m.low == 1000.0
    m = median_ci([1000.0] * 10)
    assert (m.value, m.low, m.high) == (1000.0, 1000.0, 1000.0)
    assert m.fmt(1, scale=1e3) == "1.0 [1.0, 1.0]"
    assert median_ci([None, None]).fmt() == "∞ [∞, ∞]"


def test_bootstrap_interval_bounds_and_determinism():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0])
    a, b = iqm_ci(x, seed=3), iqm_ci(x, seed=3)
    assert a == b  # the report is deterministic
    assert a.value == pytest.approx(4.5) and a.n == 10
    assert 0.0 <= a.low < 4.5 < a.high <= 9.0
    assert a.contains(4.5) and not a.contains(9.5)
    # a constant sample has a zero-width interval
    c = iqm_ci([0.7] * 10)
    assert (c.low, c.high) == pytest.approx((0.7, 0.7))
    with pytest.raises(ValueError):
        bootstrap_ci([], np.mean)


def test_bootstrap_is_stratified():
    # two strata of constant values: every stratified resample keeps 5 zeros and 5 tens, so the mean
    # is always 5; an unstratified resample of the 10 values would spread around 5
    ci = bootstrap_ci([[0.0] * 5, [10.0] * 5], np.mean, reps=2000)
    assert (ci.value, ci.low, ci.high) == (5.0, 5.0, 5.0)
    pooled = bootstrap_ci([0.0] * 5 + [10.0] * 5, np.mean, reps=2000)
    assert pooled.low < 4.0 and pooled.high > 6.0
    # rliable's [runs, tasks] layout is the same thing
    grid = np.array([[0.0, 10.0]] * 5)
    assert bootstrap_ci(grid, np.mean, reps=2000) == ci


@pytest.mark.parametrize("statistic", [np.mean, iqm])
def test_bootstrap_interval_covers_the_true_centre_about_95_percent_of_the_time(statistic):
    # normal samples of 30 seeds: the population mean and interquartile mean are both 5
    rng = np.random.default_rng(12345)
    trials, hits = 300, 0
    for i in range(trials):
        ci = bootstrap_ci(rng.normal(5.0, 2.0, size=30), statistic, reps=1000, seed=i)
        hits += ci.contains(5.0)
    # percentile intervals under-cover slightly at n = 30; 300 trials: sd of the rate ~ 0.013
    assert 0.88 <= hits / trials <= 0.99


def test_interval_formatting():
    assert Interval(0.951, 0.9, 1.0, 10).fmt() == "0.95 [0.90, 1.00]"
    assert Interval(12345.0, 9000.0, math.inf, 10).fmt(1, scale=1e3) == "12.3 [9.0, ∞]"
    assert Interval(math.nan, math.nan, math.nan, 0).fmt() == "n/a [n/a, n/a]"
