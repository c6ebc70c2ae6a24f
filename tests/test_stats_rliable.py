"""The aggregate CIs of protocol/stats.py against rliable on fixed data.

rliable does not install with the pinned stack (protocol/stats.py says why), so the reference
numbers below were computed once in a throwaway virtual environment
(``python -m venv --system-site-packages``; ``pip install -c pins rliable "pandas<3"`` with the
pins numpy==1.26.4, scipy==1.17.1: rliable 1.2.0, arch 7.2.0, pandas 2.3.3) by

    from rliable import library as rly, metrics
    np.random.seed(7)        # rliable's StratifiedBootstrap draws from numpy's global generator
    point, ci = rly.get_interval_estimates({"x": X}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=2000)

and likewise for aggregate_optimality_gap(s, 1.0), aggregate_median, aggregate_mean,
probability_of_improvement on [X, Y], create_performance_profile({"x": X}, linspace(0, 1.5, 7),
reps=2000) and the IQM curve of C (func = [aggregate_iqm(s[..., t]) for each t], reps=500), each
call after its own np.random.seed(7).  Our functions draw rliable's indices in rliable's order from
RandomState(7), so points and intervals agree to rounding, not merely to Monte Carlo error.
"""
from __future__ import annotations

import numpy as np
import pytest

from protocol import stats as st

X = np.array([[1.109, 1.293, 1.144, 0.508], [0.382, 0.82, 1.058, 0.953], [1.343, 1.025, 0.992, 0.581],
              [0.468, 1.245, 0.815, 1.043], [0.387, 0.669, 0.413, 0.567], [1.071, 0.356, 0.64, 0.849],
              [0.599, 0.724, 0.733, 0.925], [0.671, 0.882, 0.817, 0.927], [0.867, 1.297, 0.601, 1.16],
              [0.679, 0.513, 1.163, 0.668]])
Y = np.array([[0.464, 0.114, -0.134, 0.822], [0.192, 0.872, 1.247, 0.56], [0.206, 0.738, 0.867, 0.508],
              [0.606, 1.067, 1.043, 0.848], [0.297, 0.581, 0.811, 0.526], [0.386, 0.332, 0.379, 0.365],
              [0.442, 1.001, 0.32, 0.91], [0.746, 0.649, 0.31, 0.44], [1.291, 0.635, 0.788, 0.832],
              [0.969, 0.517, 0.386, 0.579]])
C = np.array([[[0.123, 0.293, 0.371, 0.502, 0.542, 0.753], [0.03, 0.114, 0.18, 0.219, 0.384, 0.443],
               [0.225, 0.309, 0.6, 0.769, 0.796, 0.982]],
              [[0.063, 0.176, 0.238, 0.324, 0.508, 0.659], [0.006, 0.281, 0.355, 0.501, 0.539, 0.654],
               [0.235, 0.306, 0.56, 0.744, 0.934, 1.206]],
              [[0.153, 0.195, 0.387, 0.577, 0.817, 0.855], [0.065, 0.345, 0.514, 0.575, 0.702, 0.82],
               [0.039, 0.217, 0.232, 0.25, 0.328, 0.439]],
              [[0.169, 0.441, 0.51, 0.555, 0.595, 0.617], [0.046, 0.113, 0.397, 0.659, 0.701, 0.935],
               [0.002, 0.201, 0.295, 0.402, 0.47, 0.639]],
              [[0.279, 0.528, 0.772, 0.926, 1.218, 1.47], [0.188, 0.455, 0.481, 0.546, 0.819, 0.873],
               [0.025, 0.142, 0.357, 0.536, 0.695, 0.918]]])

# rliable 1.2.0's output: (point, [[low], [high]])
RLIABLE = {
    "iqm": ([0.8150000000000001], [[0.7135425000000001], [0.92405625]]),
    "og": ([0.22485], [[0.16164750000000008], [0.2882756249999999]]),
    "median": ([0.82785], [[0.73798375], [0.9143312499999999]]),
    "mean": ([0.8239249999999999], [[0.7435475], [0.9056449999999999]]),
    "poi": ([0.71625], [[0.595], [0.8225]]),
    "profile": ([1.0, 1.0, 0.875, 0.55, 0.3, 0.075, 0.0],
                [[1.0, 1.0, 0.775, 0.4, 0.175, 0.0, 0.0], [1.0, 1.0, 0.975, 0.7, 0.45, 0.15, 0.0]]),
    "curve": ([0.09733333333333333, 0.2581111111111111, 0.40744444444444444, 0.5392222222222222, 0.655,
               0.7895555555555556],
              [[0.050327777777777784, 0.1959027777777778, 0.32400000000000007, 0.43137222222222227,
                0.5423277777777777, 0.6655444444444445],
               [0.16314999999999996, 0.3345555555555555, 0.4895777777777778, 0.6237888888888888,
                0.7753499999999999, 0.9213444444444444]]),
}


def check(key, res):
    point, lo, hi = (np.atleast_1d(np.asarray(v, dtype=float)) for v in res)
    ref_point, (ref_lo, ref_hi) = RLIABLE[key]
    np.testing.assert_allclose(point, ref_point, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lo, ref_lo, rtol=0, atol=1e-12)
    np.testing.assert_allclose(hi, ref_hi, rtol=0, atol=1e-12)


def test_iqm_optimality_gap_median_mean_match_rliable():
    check("iqm", st.stratified_bootstrap_iqm(X, seed=7, n_resamples=2000))
    check("og", st.optimality_gap_ci(X, 1.0, seed=7, n_resamples=2000))
    check("median", st.stratified_bootstrap([X], st.agg_median, 2000, seed=7))
    check("mean", st.stratified_bootstrap([X], st.agg_mean, 2000, seed=7))


def test_probability_of_improvement_matches_rliable():
    # rliable's probability_of_improvement(X, Y) is P(X > Y); ours is P(second argument improves on first)
    check("poi", st.probability_of_improvement_ci(Y, X, seed=7, n_resamples=2000))


def test_performance_profile_and_iqm_curve_match_rliable():
    check("profile", st.performance_profile(X, np.linspace(0.0, 1.5, 7), seed=7, n_resamples=2000))
    check("curve", st.iqm_curve(C, seed=7, n_resamples=500))


def test_the_strata_are_the_tasks():
    # per-task dicts, lists and a runs x tasks matrix are the same data; a ragged set (a task with
    # fewer runs, which rliable cannot take) resamples each task within itself
    by_task = {f"t{m}": X[:, m] for m in range(4)}
    assert st.stratified_bootstrap_iqm(by_task, seed=7, n_resamples=2000) == pytest.approx(
        st.stratified_bootstrap_iqm(X, seed=7, n_resamples=2000), abs=1e-12)
    # a task whose runs are all equal contributes no spread: with every task constant the CI is a point
    const = {"a": [0.5] * 4, "b": [0.7] * 9}
    iqm = (0.5 + 6 * 0.7) / 7                  # 13 runs, 3 trimmed at each end
    assert st.stratified_bootstrap_iqm(const, n_resamples=300) == pytest.approx((iqm, iqm, iqm))
    ragged = {"a": [0.1, 0.2, 0.3], "b": [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6]}
    v, lo, hi = st.optimality_gap_ci(ragged, seed=1, n_resamples=2000)
    # runs are never moved across tasks: task a always brings three scores <= 0.3 (gap >= 0.7 each)
    assert v == pytest.approx(1 - np.mean([0.1, 0.2, 0.3, 1, 1, 1, 1, 1, 1, 1]))
    assert 3 * 0.7 / 10 <= lo <= v <= hi <= 3 * 0.9 / 10
