"""The statistical analysis of Sec. VI (and Sec. IV-F): effect sizes, bootstrap CIs, tests,
Holm–Bonferroni, and the robust aggregates (IQM, probability of improvement).

Everything a well-kept library offers is taken from ``scipy.stats``: the bootstrap
(``bootstrap``, percentile method, 10,000 resamples), Welch's t-test (``ttest_ind`` with
``equal_var=False``), the Wilcoxon signed-rank test (``wilcoxon``), the permutation test used for
stability (``permutation_test``), the trimmed mean behind the IQM (``trim_mean``) and the
Mann–Whitney U statistic behind the probability of improvement (``mannwhitneyu``).  Written here:
Hedges' g (a formula), Holm's step-down adjustment (scipy's ``false_discovery_control`` does
Benjamini–Hochberg/Yekutieli, not Holm), the bootstrap *stratified by task* of the IQM (scipy's
bootstrap has no strata), and the percentile bootstrap of Hedges' g, which drops the resamples
where both samples came out constant (g undefined) -- scipy's would return NaN for the interval.

Sign conventions: ``hedges_g(base, h)`` is positive when the H-variant's mean is larger.  Whether
larger is better depends on the endpoint (fewer steps to 80% is better); the report's percentage
changes are oriented so that positive always means "the H-variant is better" (see report.py).
"""
from __future__ import annotations

import math
import warnings
from typing import Callable, Mapping, Sequence

import numpy as np
from scipy import stats

N_BOOT = 10_000
CONFIDENCE = 0.95


def _arr(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).ravel()
    return a[np.isfinite(a)]


# --------------------------------------------------------------------------------------------
# Effect size
# --------------------------------------------------------------------------------------------

def hedges_correction(nx: int, ny: int) -> float:
    """J = 1 - 3 / (4 (nx + ny) - 9), the usual approximation of the exact gamma-function factor."""
    return 1.0 - 3.0 / (4.0 * (nx + ny) - 9.0)


def hedges_g(x, y) -> float:
    """Hedges' g of y against x: J * (mean(y) - mean(x)) / s_pooled (Sec. VI "Effect sizes").

    s_pooled = sqrt(((nx-1) sx^2 + (ny-1) sy^2) / (nx + ny - 2)), sample variances (ddof = 1).
    NaN when a sample has fewer than two values or both samples are constant (s_pooled = 0).
    """
    x, y = _arr(x), _arr(y)
    nx, ny = len(x), len(y)
    if nx < 2 or ny < 2:
        return float("nan")
    sp = math.sqrt(((nx - 1) * x.var(ddof=1) + (ny - 1) * y.var(ddof=1)) / (nx + ny - 2))
    if sp == 0.0:
        return float("nan")
    return hedges_correction(nx, ny) * (y.mean() - x.mean()) / sp


# --------------------------------------------------------------------------------------------
# Bootstrap confidence intervals (percentile, 10,000 resamples)
# --------------------------------------------------------------------------------------------

def bootstrap_ci(statistic: Callable, *samples, paired: bool = False, n_resamples: int = N_BOOT,
                 confidence: float = CONFIDENCE, seed: int = 0, vectorized: bool = True) -> tuple[float, float]:
    """Percentile bootstrap CI of ``statistic(*samples)`` via ``scipy.stats.bootstrap``.

    With several samples and ``paired=False`` each sample is resampled on its own (the bootstrap
    "stratified by method" of Sec. VI); ``paired=True`` resamples seed indices jointly.
    ``statistic`` must accept an ``axis`` keyword when ``vectorized``.  Returns (nan, nan) when a
    sample has fewer than two values.
    """
    data = tuple(_arr(s) for s in samples)
    if any(len(d) < 2 for d in data):
        return float("nan"), float("nan")
    if paired and len({len(d) for d in data}) != 1:
        raise ValueError("bootstrap_ci: paired samples must have the same length")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # degenerate (constant) samples give a point interval
        res = stats.bootstrap(data, statistic, n_resamples=n_resamples, confidence_level=confidence,
                              method="percentile", paired=paired, vectorized=vectorized,
                              random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def _hedges_axis(x, y, axis=-1):
    nx, ny = x.shape[axis], y.shape[axis]
    sp = np.sqrt(((nx - 1) * x.var(axis=axis, ddof=1) + (ny - 1) * y.var(axis=axis, ddof=1)) / (nx + ny - 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        return hedges_correction(nx, ny) * (y.mean(axis=axis) - x.mean(axis=axis)) / sp


def hedges_g_ci(x, y, seed: int = 0, n_resamples: int = N_BOOT) -> tuple[float, float]:
    """95% bootstrap percentile CI of Hedges' g (each method resampled on its own)."""
    x, y = _arr(x), _arr(y)
    if len(x) < 2 or len(y) < 2 or (np.ptp(x) == 0 and np.ptp(y) == 0):
        return float("nan"), float("nan")
    # resamples where both samples are constant give inf/nan; keep the finite ones
    rng = np.random.default_rng(seed)
    xb = x[rng.integers(0, len(x), (n_resamples, len(x)))]
    yb = y[rng.integers(0, len(y), (n_resamples, len(y)))]
    g = _hedges_axis(xb, yb, axis=-1)
    g = g[np.isfinite(g)]
    if len(g) == 0:
        return float("nan"), float("nan")
    a = (1 - CONFIDENCE) / 2
    return float(np.quantile(g, a)), float(np.quantile(g, 1 - a))


def mean_ci(x, seed: int = 0) -> tuple[float, float]:
    return bootstrap_ci(np.mean, x, seed=seed)


def median_ci(x, seed: int = 0) -> tuple[float, float]:
    return bootstrap_ci(np.median, x, seed=seed)


def paired_difference_ci(x, y, seed: int = 0) -> tuple[float, float]:
    """CI of the mean of the per-seed differences y - x."""
    d = _arr(np.asarray(y, dtype=np.float64) - np.asarray(x, dtype=np.float64))
    return bootstrap_ci(np.mean, d, seed=seed)


# --------------------------------------------------------------------------------------------
# Tests
# --------------------------------------------------------------------------------------------

def welch_p(x, y) -> float:
    """Two-sided Welch's t-test p-value; NaN with fewer than two values per side; 1.0 when both
    samples are constant and equal, 0.0 when constant and different."""
    x, y = _arr(x), _arr(y)
    if len(x) < 2 or len(y) < 2:
        return float("nan")
    if np.ptp(x) == 0 and np.ptp(y) == 0:
        return 1.0 if x[0] == y[0] else 0.0
    return float(stats.ttest_ind(x, y, equal_var=False).pvalue)


def wilcoxon_p(x, y) -> float:
    """Two-sided Wilcoxon signed-rank p-value of the paired differences y - x (paired by seed).

    Pairs where either value is missing are dropped; all-zero differences mean "no evidence of a
    difference" and return 1.0 (scipy would refuse); fewer than two pairs return NaN.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    d = y[ok] - x[ok]
    if len(d) < 2:
        return float("nan")
    if np.all(d == 0):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(stats.wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)


def cv(x, axis=-1):
    """std / |mean| (ddof = 1) along ``axis`` -- the stability endpoint, vectorised for resampling."""
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.std(x, axis=axis, ddof=1) / np.abs(np.mean(x, axis=axis))


def stability_p(x, y, seed: int = 0, n_resamples: int = N_BOOT) -> float:
    """Two-sided permutation test of cv(y) - cv(x): the final scores of the two methods' seeds are
    pooled and re-split at random (``scipy.stats.permutation_test``, independent samples).

    Stability is one number per method and task, so a seed-level test is needed to give it a
    p-value; the permutation test asks how often a random split of the pooled seeds gives a
    coefficient-of-variation gap at least as large as the observed one.
    """
    x, y = _arr(x), _arr(y)
    if len(x) < 2 or len(y) < 2:
        return float("nan")

    def diff(a, b, axis=-1):
        return cv(b, axis) - cv(a, axis)

    obs = diff(x, y)
    if not np.isfinite(obs):
        return float("nan")
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore")
        res = stats.permutation_test((x, y), diff, permutation_type="independent", vectorized=True,
                                     n_resamples=n_resamples, alternative="two-sided",
                                     random_state=np.random.default_rng(seed))
    return float(res.pvalue)


# --------------------------------------------------------------------------------------------
# Multiple comparisons
# --------------------------------------------------------------------------------------------

def holm(pvalues: Sequence[float]) -> np.ndarray:
    """Holm–Bonferroni step-down adjusted p-values (family-wise error control).

    Sort the m p-values ascending, multiply the i-th (0-based) by (m - i), make the sequence
    non-decreasing with a running maximum and cap it at 1.  NaN entries (tests that could not be
    run) stay NaN and do not count towards m.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    ok = np.nonzero(np.isfinite(p))[0]
    m = len(ok)
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    adjusted = np.maximum.accumulate(p[order] * (m - np.arange(m)))
    out[order] = np.minimum(adjusted, 1.0)
    return out


def stars(p_adj: float) -> str:
    if not np.isfinite(p_adj):
        return ""
    return "***" if p_adj < 0.001 else "**" if p_adj < 0.01 else "*" if p_adj < 0.05 else ""


# --------------------------------------------------------------------------------------------
# Robust aggregates (Agarwal et al. 2021): IQM with stratified bootstrap, probability of improvement
# --------------------------------------------------------------------------------------------

def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% (``scipy.stats.trim_mean`` at 25%)."""
    x = _arr(x)
    return float(stats.trim_mean(x, 0.25)) if len(x) else float("nan")


def stratified_bootstrap_iqm(scores_by_task: Mapping[str, Sequence[float]], seed: int = 0,
                             n_resamples: int = N_BOOT) -> tuple[float, float, float]:
    """IQM over all runs of all tasks, with a CI from resampling runs *within* each task.

    Returns (iqm, low, high).  Each resample keeps every task's number of runs, so that a task with
    many seeds cannot crowd out another.
    """
    groups = [_arr(v) for v in scores_by_task.values()]
    groups = [g for g in groups if len(g)]
    if not groups:
        return float("nan"), float("nan"), float("nan")
    point = iqm(np.concatenate(groups))
    rng = np.random.default_rng(seed)
    resampled = np.concatenate([g[rng.integers(0, len(g), (n_resamples, len(g)))] for g in groups], axis=1)
    boot = stats.trim_mean(resampled, 0.25, axis=1)
    a = (1 - CONFIDENCE) / 2
    return point, float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a))


def probability_of_improvement(x, y, higher_is_better: bool = True) -> float:
    """P(Y > X) (+ half the ties) for a random run of each method: U / (nx ny) of Mann–Whitney."""
    x, y = _arr(x), _arr(y)
    if not len(x) or not len(y):
        return float("nan")
    if not higher_is_better:
        x, y = -x, -y
    u = stats.mannwhitneyu(y, x, alternative="two-sided").statistic
    return float(u / (len(x) * len(y)))
