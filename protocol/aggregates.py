"""Aggregates over pairs (Table 2's intervals and rliable's robust aggregates): a bootstrap of the
runs within each task and method, the scores normalised by each pair's baseline, IQM, optimality
gap, probability of improvement, performance profiles and IQM sample-efficiency curves
(protocol/stats.py holds the estimators).
"""
from __future__ import annotations

import math

import numpy as np

from protocol import stats as st
from protocol.comparisons import _final_change, _stab_reduction, _steps_reduction

PROFILE_POINTS = 31
CURVE_POINTS = 21          # IQM curves on 0%, 5%, ..., 100% of each run's budget


def _pair_medians(pairs: list[dict], group_index: dict, included: dict[str, list[bool]]):
    """The statistic of Table 2's CI: per resample, the median over pairs of each endpoint's Δ%."""
    def stat(*sets):
        cols = []
        for key, fn, col in (("d_steps_pct", _steps_reduction, 0), ("d_final_pct", _final_change, 1),
                             ("d_stab_pct", _stab_reduction, 1)):
            vals = []
            for c, use in zip(pairs, included[key]):
                if not use:
                    continue
                b = sets[group_index[(c["task"], c["base"])]][0][..., col]
                h = sets[group_index[(c["task"], c["method"])]][0][..., col]
                vals.append(fn(b, h, axis=1))
            cols.append(np.nanmedian(np.stack(vals, axis=-1), axis=-1) if vals else
                        np.full(sets[0][0].shape[0], np.nan))
        return np.stack(cols, axis=-1)
    return stat


def table2_intervals(pairs: list[dict], by_group: dict, n_boot: int, seed: int = 0) -> dict[str, tuple[float, float]]:
    """95% CIs of the medians over pairs of Δsteps%, Δfinal%, Δstab%: every (task, method) group's
    runs are resampled within the group (each group once per resample, shared by the pairs that use
    it), each pair's Δ% recomputed, and the median over the pairs taken -- rliable's stratified
    bootstrap with the groups as strata.  A pair enters an endpoint only where its own Δ% is defined."""
    keys = sorted({(c["task"], c["base"]) for c in pairs} | {(c["task"], c["method"]) for c in pairs})
    group_index = {k: i for i, k in enumerate(keys)}
    sets = [[np.array([[r["steps_to_80"], r["final_score"]] for r in by_group[k]], dtype=float)] for k in keys]
    included = {key: [math.isfinite(c[key]) for c in pairs] for key in ("d_steps_pct", "d_final_pct", "d_stab_pct")}
    if not pairs:
        return {}
    _, lo, hi = st.stratified_bootstrap(sets, _pair_medians(pairs, group_index, included), n_boot, seed=seed,
                                        order="sets")
    return {key: (float(lo[i]), float(hi[i])) if sum(included[key]) else (float("nan"), float("nan"))
            for i, key in enumerate(("d_steps_pct", "d_final_pct", "d_stab_pct"))}


def _normalised(pairs: list[dict], thresholds: dict, by_group: dict, groups: dict) -> dict:
    """Per side ('base', 'h') and stratum (task, pair): the runs' final scores and evaluation curves
    normalised by the pair's baseline, (score - s0) / (plateau - s0): 0 where the baseline started,
    1 at its plateau.  Pairs whose baseline never improved (plateau <= s0) are left out."""
    out = {"final": {"base": {}, "h": {}}, "curve": {"base": {}, "h": {}}, "left_out": []}
    grid = np.linspace(0.0, 1.0, CURVE_POINTS)
    for c in pairs:
        thr = thresholds[(c["task"], c["base"])]
        span = thr.plateau - thr.s0
        if not span > 0:
            out["left_out"].append(f"{c['task']} {c['pair']}")
            continue
        stratum = (c["task"], c["pair"])
        for side, m in (("base", c["base"]), ("h", c["method"])):
            out["final"][side][stratum] = [(r["final_score"] - thr.s0) / span for r in by_group[(c["task"], m)]]
            out["curve"][side][stratum] = np.stack(
                [(np.interp(grid * max(r.budget, r.steps[-1]), r.steps, r.returns) - thr.s0) / span
                 for r in groups[(c["task"], m)]])
    return out


def robust_rows(norm: dict, pairs: list[dict], by_group: dict, n_boot: int) -> list[dict]:
    """IQM and optimality gap of the normalised final scores per side, and the probability of
    improvement of each endpoint over the pairs, with their stratified bootstrap CIs."""
    rows = []
    strata = sorted(norm["final"]["base"])
    for side, label in (("base", "base algorithms"), ("h", "H-variants")):
        scores = [norm["final"][side][k] for k in strata]
        v, lo, hi = st.stratified_bootstrap_iqm(scores, n_resamples=n_boot)
        rows.append({"Statistic": f"IQM of normalised final score, {label}", "Value": v, "CI low (95%)": lo,
                     "CI high (95%)": hi, "Runs": sum(len(s) for s in scores), "Strata": len(scores)})
        v, lo, hi = st.optimality_gap_ci(scores, 1.0, n_resamples=n_boot)
        rows.append({"Statistic": f"Optimality gap (gamma = 1, the baseline plateau), {label}", "Value": v,
                     "CI low (95%)": lo, "CI high (95%)": hi, "Runs": sum(len(s) for s in scores),
                     "Strata": len(scores)})
    for key, label, lower in (("steps_to_80", "P(H needs fewer steps to 80%)", True),
                              ("final_score", "P(H final > base final)", False)):
        xs, ys = [], []
        for c in pairs:
            sign = -1.0 if lower else 1.0
            xs.append([sign * r[key] for r in by_group[(c["task"], c["base"])]])
            ys.append([sign * r[key] for r in by_group[(c["task"], c["method"])]])
        v, lo, hi = st.probability_of_improvement_ci(xs, ys, n_resamples=n_boot)
        rows.append({"Statistic": f"{label}, mean over pairs", "Value": v, "CI low (95%)": lo, "CI high (95%)": hi,
                     "Runs": sum(len(x) + len(y) for x, y in zip(xs, ys)), "Strata": len(xs)})
    return rows


def profiles_and_curves(norm: dict, n_boot: int) -> tuple[list[dict], list[dict], dict]:
    """Performance profiles and IQM sample-efficiency curves per side: (profile rows, curve rows, the
    arrays the figures draw)."""
    aggregates: dict = {}
    strata = sorted(norm["final"]["base"])
    allv = np.concatenate([np.asarray(norm["final"][s][k], dtype=float) for s in ("base", "h") for k in strata])
    allv = allv[np.isfinite(allv)]
    taus = np.linspace(min(0.0, float(allv.min())), max(1.5, float(allv.max())), PROFILE_POINTS)
    prof_rows, curve_rows = [{"tau": float(t)} for t in taus], [{"budget_frac": float(f)}
                                                                 for f in np.linspace(0, 1, CURVE_POINTS)]
    for side in ("base", "h"):
        p, lo, hi = st.performance_profile([norm["final"][side][k] for k in strata], taus, n_resamples=n_boot)
        cv_, clo, chi = st.iqm_curve([norm["curve"][side][k] for k in strata], n_resamples=n_boot)
        aggregates[side] = {"profile": (p, lo, hi), "curve": (cv_, clo, chi)}
        for i, r in enumerate(prof_rows):
            r.update({side: float(p[i]), f"{side}_lo": float(lo[i]), f"{side}_hi": float(hi[i])})
        for i, r in enumerate(curve_rows):
            r.update({side: float(cv_[i]), f"{side}_lo": float(clo[i]), f"{side}_hi": float(chi[i])})
    aggregates["taus"] = taus
    return prof_rows, curve_rows, aggregates
