"""Statistics of Sec. VI against hand computations and against scipy on synthetic data."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from protocol import stats as st


def test_hedges_g_worked_example():
    # x: mean 3, y: mean 5, both sample sd sqrt(2.5); d = 2 / sqrt(2.5) = 1.264911
    # J = 1 - 3 / (4 * (5 + 5) - 9) = 28/31;  g = 1.264911 * 28/31 = 1.142500
    x, y = [1, 2, 3, 4, 5], [3, 4, 5, 6, 7]
    assert st.hedges_correction(5, 5) == pytest.approx(28 / 31)
    assert st.hedges_g(x, y) == pytest.approx(2 / math.sqrt(2.5) * 28 / 31, rel=1e-12)
    assert st.hedges_g(x, y) == pytest.approx(1.142500, abs=1e-6)
    assert st.hedges_g(y, x) == pytest.approx(-st.hedges_g(x, y))


def test_hedges_g_unequal_sizes_and_degenerate():
    x, y = [0.0, 1.0, 2.0], [1.0, 2.0, 3.0, 4.0, 10.0]
    sp = math.sqrt((2 * np.var(x, ddof=1) + 4 * np.var(y, ddof=1)) / 6)
    assert st.hedges_g(x, y) == pytest.approx((1 - 3 / 23) * (np.mean(y) - np.mean(x)) / sp)
    assert math.isnan(st.hedges_g([1, 1], [1, 1]))
    assert math.isnan(st.hedges_g([1], [1, 2]))


def test_hedges_g_ci_brackets_the_estimate():
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 1, 10), rng.normal(1.5, 1, 10)
    lo, hi = st.hedges_g_ci(x, y)
    assert lo < st.hedges_g(x, y) < hi and lo > 0


def test_holm_on_the_textbook_example():
    # Holm (1979) as in the Wikipedia example: p = (0.01, 0.04, 0.03, 0.005), m = 4.
    # sorted: 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, 0.04*1 = 0.04 -> running max 0.06
    adj = st.holm([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(adj, [0.03, 0.06, 0.06, 0.02])
    assert list(adj < 0.05) == [True, False, False, True]     # H1 and H4 rejected


def test_holm_caps_at_one_and_skips_nan():
    adj = st.holm([0.5, float("nan"), 0.4])
    assert math.isnan(adj[1])
    np.testing.assert_allclose(adj[[0, 2]], [0.8, 0.8])          # m = 2: 0.4*2 = 0.8, max(0.5, 0.8)
    np.testing.assert_allclose(st.holm([0.9, 0.8]), [1.0, 1.0])
    assert st.holm([]).shape == (0,)


def test_welch_and_wilcoxon_match_scipy():
    rng = np.random.default_rng(1)
    x, y = rng.normal(0, 1, 10), rng.normal(0.8, 2, 10)
    assert st.welch_p(x, y) == pytest.approx(sps.ttest_ind(x, y, equal_var=False).pvalue)
    assert st.wilcoxon_p(x, y) == pytest.approx(sps.wilcoxon(y - x).pvalue)
    assert st.wilcoxon_p(x, x) == 1.0                        # all-zero differences
    assert st.welch_p([1, 1], [1, 1]) == 1.0 and st.welch_p([1, 1], [2, 2]) == 0.0
    # a missing value drops that pair only
    x2, y2 = x.copy(), y.copy()
    x2[0] = np.nan
    assert st.wilcoxon_p(x2, y2) == pytest.approx(sps.wilcoxon(y[1:] - x[1:]).pvalue)


def test_bootstrap_ci_is_scipys_percentile_interval():
    rng = np.random.default_rng(2)
    x = rng.normal(3, 1, 10)
    lo, hi = st.mean_ci(x, seed=5)
    ref = sps.bootstrap((x,), np.mean, n_resamples=10_000, method="percentile",
                        random_state=np.random.default_rng(5)).confidence_interval
    assert (lo, hi) == pytest.approx((ref.low, ref.high))
    assert lo < x.mean() < hi
    mlo, mhi = st.median_ci(x)
    assert mlo <= np.median(x) <= mhi
    d = st.paired_difference_ci(x, x + 1.0)
    assert d == pytest.approx((1.0, 1.0))                    # constant differences: a point interval
    assert all(math.isnan(v) for v in st.mean_ci([1.0]))


def test_stability_permutation_test():
    rng = np.random.default_rng(3)
    noisy = 10 + rng.normal(0, 5, 10)
    steady = 10 + rng.normal(0, 0.2, 10)
    assert st.stability_p(noisy, steady) < 0.01
    assert st.stability_p(noisy, noisy[::-1]) > 0.5
    assert st.cv([1.0, 2.0, 3.0]) == pytest.approx(0.5)


def test_iqm_and_probability_of_improvement():
    assert st.iqm(np.arange(1, 9)) == pytest.approx(4.5)       # mean of 3, 4, 5, 6
    v, lo, hi = st.stratified_bootstrap_iqm({"a": [1, 2, 3, 4], "b": [5, 6, 7, 8]})
    assert v == pytest.approx(4.5) and lo <= v <= hi
    assert st.probability_of_improvement([0, 1], [2, 3]) == 1.0
    assert st.probability_of_improvement([2, 3], [0, 1]) == 0.0
    assert st.probability_of_improvement([1, 1], [1, 1]) == 0.5
    # fewer steps is better
    assert st.probability_of_improvement([200, 300], [100, 150], higher_is_better=False) == 1.0


def test_stars():
    assert st.stars(0.0005) == "***" and st.stars(0.04) == "*" and st.stars(0.2) == "" and st.stars(float("nan")) == ""
