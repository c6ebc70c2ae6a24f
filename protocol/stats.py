"""The statistical analysis of Sec. VI (and Sec. IV-F): effect sizes, bootstrap CIs, tests,
Holm–Bonferroni, and the robust aggregates (IQM, optimality gap, performance profiles, probability
of improvement, IQM sample-efficiency curves).

Everything a well-kept library offers is taken from ``scipy.stats``: the bootstrap
(``bootstrap``, percentile method, 10,000 resamples), Welch's t-test (``ttest_ind`` with
``equal_var=False``), the Wilcoxon signed-rank test (``wilcoxon``), the permutation test used for
stability (``permutation_test``), the trimmed mean behind the IQM (``trim_mean``) and the
Mann–Whitney U statistic behind the probability of improvement (``mannwhitneyu``).  Written here:
Hedges' g (a formula), Holm's step-down adjustment (scipy's ``false_discovery_control`` does
Benjamini–Hochberg/Yekutieli, not Holm), the percentile bootstrap of Hedges' g, which drops the
resamples where both samples came out constant (g undefined) -- scipy's would return NaN for the
interval -- and the bootstrap *stratified by task* behind every aggregate CI (scipy's bootstrap has
no strata; rliable's is not installable with the pinned stack, see below).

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
# Robust aggregates (Agarwal et al. 2021, the method of rliable): a bootstrap stratified by task
# --------------------------------------------------------------------------------------------
#
# rliable (1.2.0) is not a dependency: with the pinned numpy 1.26.4 it resolves to arch 7.2 with
# pandas 3, which does not import (arch's deprecate_kwarg), and unconstrained it moves numpy to 2.x.
# What it computes is written here on numpy/scipy and checked against it on fixed data in
# tests/test_stats_rliable.py.  The resampling is rliable's StratifiedBootstrap: in each of the
# ``n_resamples`` replications every task's runs are drawn with replacement from that task's runs
# alone (the tasks themselves are kept), so the interval carries the seed uncertainty of every task
# and a task with many seeds cannot crowd out another.  With several score sets (e.g. an algorithm X
# and an algorithm Y for the probability of improvement) each set is resampled on its own
# (rliable's StratifiedIndependentBootstrap).  The draws are those of rliable, in its order, from
# ``numpy.random.RandomState(seed)`` instead of numpy's global generator: a set whose tasks all have
# n runs takes one ``choice(n, (n, tasks, ...))`` per replication, a ragged set (tasks with different
# numbers of runs, which rliable cannot take) one ``choice(n_m, (n_m, ...))`` per task and
# replication.  The interval
# is the percentile one (``np.percentile`` of the replications at 2.5 and 97.5), as rliable/arch.


def _task_arrays(scores) -> list[np.ndarray]:
    """A score set as a list of per-task arrays, runs first: a mapping task -> runs, a sequence of
    per-task run arrays, or a 2-D+ array (runs x tasks x ...) as rliable takes it.  Non-finite runs
    and tasks without runs are left out."""
    if isinstance(scores, np.ndarray):
        if scores.ndim < 2:
            raise ValueError("a score matrix must be runs x tasks (x ...)")
        tasks = [scores[:, m] for m in range(scores.shape[1])]
    else:
        tasks = list(scores.values()) if isinstance(scores, Mapping) else list(scores)
    out = []
    for t in tasks:
        a = np.asarray(t, dtype=np.float64)
        if a.ndim == 1:
            a = a[np.isfinite(a)]
        else:
            a = a[np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)]
        if len(a):
            out.append(a)
    return out


def _indices(rs: np.random.RandomState, tasks: list[np.ndarray], reps: int) -> list[np.ndarray]:
    """Resampling indices of one score set for ``reps`` replications: per task (reps, n_m, ...).

    ``randint(0, n, size)`` is what ``RandomState.choice(n, size, replace=True)`` draws (rliable's
    call), without choice's overhead; one call for many replications gives the numbers of as many
    calls in a row.
    """
    if len({t.shape for t in tasks}) == 1:               # rectangular: rliable's (n, tasks, ...) per replication
        n = len(tasks[0])
        idx = rs.randint(0, n, size=(reps, n, len(tasks)) + tasks[0].shape[1:])
        return [idx[:, :, m] for m in range(len(tasks))]
    return [rs.randint(0, len(t), size=(reps,) + t.shape) for t in tasks]


def _resample(tasks: list[np.ndarray], idx: list[np.ndarray]) -> list[np.ndarray]:
    return [np.take_along_axis(t[None], i, axis=1) for t, i in zip(tasks, idx)]


def stratified_bootstrap(sets: Sequence, statistic: Callable, n_resamples: int = N_BOOT,
                         confidence: float = CONFIDENCE, seed: int = 0, chunk: int = 1000, order: str = "rliable"
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point estimate and percentile CI of ``statistic`` under the stratified bootstrap above.

    ``sets``: one or more score sets (see ``_task_arrays``).  ``statistic(*resampled)`` receives, for
    each set, a list of per-task arrays with a leading replication axis, shape (B, n_runs, ...), and
    returns an array (B,) or (B, K).  Returns (point, low, high), each of shape (K,) (K = 1 for a
    scalar statistic); NaNs where a set is empty.  ``order="rliable"`` draws replication by
    replication, set after set, as rliable does; ``order="sets"`` draws a chunk of replications of
    one set after the other (the same resampling, other random numbers, far fewer calls when there
    are many sets).
    """
    data = [_task_arrays(s) for s in sets]
    if any(not d for d in data):
        nan = np.full(1, np.nan)
        return nan, nan.copy(), nan.copy()
    point = np.atleast_1d(np.asarray(statistic(*[[t[None] for t in d] for d in data]), dtype=np.float64)
                          ).reshape(-1)
    rs = np.random.RandomState(seed)
    results = []
    done = 0
    while done < n_resamples:
        b = min(chunk, n_resamples - done)
        # replication by replication, set after set (rliable's order): one chunk of replications at a time
        if len(data) == 1 or order == "sets":
            idx = [_indices(rs, d, b) for d in data]
        else:
            per_rep = [[_indices(rs, d, 1) for d in data] for _ in range(b)]
            idx = [[np.concatenate([per_rep[r][k][m] for r in range(b)]) for m in range(len(d))]
                   for k, d in enumerate(data)]
        draws = [_resample(d, i) for d, i in zip(data, idx)]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            results.append(np.asarray(statistic(*draws), dtype=np.float64).reshape(b, -1))
        done += b
    res = np.concatenate(results)
    a = (1 - confidence) / 2
    with np.errstate(invalid="ignore"):
        lo, hi = np.percentile(res, [100 * a, 100 * (1 - a)], axis=0)
    return point, lo, hi


def _pooled(tasks: list[np.ndarray]) -> np.ndarray:
    """All runs of all tasks side by side: (B, sum of n_runs, ...)."""
    return np.concatenate(tasks, axis=1)


def agg_iqm(tasks):
    """IQM over every run of every task (rliable's aggregate_iqm): the 25% trimmed mean."""
    return stats.trim_mean(_pooled(tasks), 0.25, axis=1)


def agg_optimality_gap(tasks, gamma: float = 1.0):
    """gamma - mean(min(score, gamma)) over every run (rliable's aggregate_optimality_gap)."""
    return gamma - np.mean(np.minimum(_pooled(tasks), gamma), axis=1)


def agg_mean(tasks):
    """Mean over tasks of each task's mean over runs (rliable's aggregate_mean)."""
    return np.mean(np.stack([t.mean(axis=1) for t in tasks], axis=-1), axis=-1)


def agg_median(tasks):
    """Median over tasks of each task's mean over runs (rliable's aggregate_median)."""
    return np.median(np.stack([t.mean(axis=1) for t in tasks], axis=-1), axis=-1)


def score_distribution(tasks, taus):
    """Share of all runs (every task) whose score is above each tau: rliable's performance profile
    (``create_performance_profile`` with ``use_score_distribution=True``)."""
    x = _pooled(tasks)
    return (x[..., None] > np.asarray(taus, dtype=np.float64)).mean(axis=1)


def agg_probability_of_improvement(tasks_x, tasks_y):
    """P(X > Y) + half of P(X = Y) for a random run of X and one of Y on the same task, averaged over
    tasks (rliable's probability_of_improvement; ties count half, as in Mann-Whitney's U)."""
    per_task = []
    for x, y in zip(tasks_x, tasks_y):
        gt = (x[:, :, None] > y[:, None, :]).mean(axis=(1, 2))
        eq = (x[:, :, None] == y[:, None, :]).mean(axis=(1, 2))
        per_task.append(gt + 0.5 * eq)
    return np.mean(np.stack(per_task, axis=-1), axis=-1)


def _one(res) -> tuple[float, float, float]:
    point, lo, hi = res
    return float(point[0]), float(lo[0]), float(hi[0])


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% (``scipy.stats.trim_mean`` at 25%)."""
    x = _arr(x)
    return float(stats.trim_mean(x, 0.25)) if len(x) else float("nan")


def stratified_bootstrap_iqm(scores_by_task, seed: int = 0, n_resamples: int = N_BOOT) -> tuple[float, float, float]:
    """IQM over all runs of all tasks, with its stratified-bootstrap 95% CI: (iqm, low, high)."""
    return _one(stratified_bootstrap([scores_by_task], agg_iqm, n_resamples, seed=seed))


def optimality_gap_ci(scores_by_task, gamma: float = 1.0, seed: int = 0,
                      n_resamples: int = N_BOOT) -> tuple[float, float, float]:
    """Optimality gap (scores normalised so that 1 is the target) with its stratified-bootstrap CI."""
    return _one(stratified_bootstrap([scores_by_task], lambda t: agg_optimality_gap(t, gamma), n_resamples,
                                     seed=seed))


def performance_profile(scores_by_task, taus, seed: int = 0, n_resamples: int = N_BOOT
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Score distribution at each tau with pointwise stratified-bootstrap CIs: (profile, low, high)."""
    return stratified_bootstrap([scores_by_task], lambda t: score_distribution(t, taus), n_resamples, seed=seed)


def iqm_curve(curves_by_task, seed: int = 0, n_resamples: int = N_BOOT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM across runs at each point of a common step grid (per task an array runs x points), with
    pointwise stratified-bootstrap CIs: rliable's sample-efficiency curve."""
    return stratified_bootstrap([curves_by_task], agg_iqm, n_resamples, seed=seed)


def probability_of_improvement_ci(x_by_task, y_by_task, seed: int = 0,
                                  n_resamples: int = N_BOOT) -> tuple[float, float, float]:
    """Average probability that Y improves on X (tasks matched by position or key), with the
    independent stratified-bootstrap CI (X and Y resampled on their own, within each task)."""
    if isinstance(x_by_task, Mapping) and isinstance(y_by_task, Mapping):
        keys = [k for k in x_by_task if k in y_by_task]
        x_by_task, y_by_task = [x_by_task[k] for k in keys], [y_by_task[k] for k in keys]
    xs, ys = _task_arrays(x_by_task), _task_arrays(y_by_task)
    if len(xs) != len(ys):
        raise ValueError("probability_of_improvement_ci: X and Y need runs on the same tasks")
    return _one(stratified_bootstrap([ys, xs], agg_probability_of_improvement, n_resamples, seed=seed))


def probability_of_improvement(x, y, higher_is_better: bool = True) -> float:
    """P(Y > X) (+ half the ties) for a random run of each method: U / (nx ny) of Mann–Whitney."""
    x, y = _arr(x), _arr(y)
    if not len(x) or not len(y):
        return float("nan")
    if not higher_is_better:
        x, y = -x, -y
    u = stats.mannwhitneyu(y, x, alternative="two-sided").statistic
    return float(u / (len(x) * len(y)))
