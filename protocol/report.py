"""The report: from a folder of run folders to the paper's tables and figures (Sec. V-D, VI, VII).

    python run.py --report runs [--report-out report]
    python -m protocol.report runs [--out report] [--family paper|full] [--n-boot 10000]

What is used.  A run counts when its summary.json says ``"status": "finished"``; failed runs,
unreadable folders and runs whose evaluations end elsewhere than the other seeds' (without being
early-stopped) are left out, evaluation rows that are not finite numbers are dropped from their
run, and each of these is listed under "Left out" in report.md with its reason.  Every n printed is
the number of runs the number was computed from.  Warnings name groups with fewer than five seeds,
a method without its partner, and pairs whose baseline final score is too close to zero (relative to
the task's return range) for a relative change to mean anything (then the absolute change is given).

Per run (``per_run.csv``): steps to 80% of the baseline's threshold, final score, budget used,
wall-clock.  Per task and comparison (``comparisons.csv``, every number): median ± IQR and
mean ± SE of each endpoint, Hedges' g with a 10,000-sample bootstrap 95% CI, Welch's t-test,
Wilcoxon signed-rank paired by seed, stability with a permutation test, Holm-adjusted p-values.
Tables (CSV and Markdown): Table 2 (aggregate), Table 3 (domains), Tables 3a-3e (per task and pair),
the tests with their Holm families, the secondary baselines, the ablations (as a list and as
none / HP only / HR only / HP+HR per task and pair), the robustness stress test, the robust
aggregates (IQM, optimality gap, probability of improvement, performance profiles, IQM
sample-efficiency curves; rliable's method, protocol/stats.py) and the overhead table (Sec. IV-H).
Figures (PNG): convergence curves (Fig. 2), ablations vs beta0 / lambda (Fig. 3), per-task
steps-to-80% reduction (Fig. 4), IQM sample-efficiency curves (Fig. 5), performance profiles
(Fig. 6), and from the runs' audit logs (audit.jsonl) the log-odds contributions by component
(Fig. 1a) and the predicate shaping contributions (Fig. 1b).  A figure that cannot be drawn is
named in report.md with the reason.

Comparisons and Holm families (Sec. VI):
* the pairs: each H-variant ``h-X`` against its parent ``X`` on the same task, found from the
  folders present (any task, any base); 3 endpoints each.  ``family="paper"`` (the default) is the
  paper's primary family of "10 tasks x 3 endpoints": one primary pair per task (Sec. VI names the
  base by domain: DQN for Atari, A2C for the grid and planning tasks, PPO for Procgen, SAC for
  continuous control; a task without that base takes its first pair in the order dqn, a2c, ppo, sac, then by
  name); the other pairs form a family of their own.  ``family="full"`` puts every pair in one
  family.  LunarLanderContinuous-v2 is the paper's LunarLander-v2 (the SAC pair of Table 3c), so
  the two count as one task;
* secondary families, each with its own Holm correction: ``pbrs-ppo`` vs ``ppo``, ``rnd-ppo`` vs
  ``ppo``, the ablations (``h-X+<tag>`` vs ``X``), and the stress test (``h-X+corrupt25`` vs the
  clean ``h-X``, reported as Delta_robust).
The p-value adjusted in the tables is Welch's for steps and final score and the permutation test's
for stability; Wilcoxon p-values are reported beside them and Holm-adjusted in the same families.
Each table's caption states its family and m.  Significance in Table 2 is counted per task: a task
counts when its primary pair improves with adjusted p < 0.05.

Sign convention of the percentage changes: positive means the H-variant is better.
    Δsteps% = (median_base - median_H) / median_base * 100      (fewer steps is better)
    Δfinal% = (mean_H - mean_base) / |mean_base| * 100          (higher return is better)
    Δstab%  = (stab_base - stab_H) / stab_base * 100            (lower std/|mean| is better)
    Delta_robust = (metric_corrupt - metric_clean) / |metric_clean| * 100   (Sec. VIII-A, raw sign)
Aggregate CIs (Table 2, probability of improvement, IQM, optimality gap, profiles, curves) come from
a bootstrap of the runs within each task and method (the thresholds stay those of all seeds), so
they carry the seed uncertainty of every pair.  All bootstraps are seeded: the same folders give
byte-identical tables.  Every file is written to a temporary name and renamed into place.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from hp_hr.variants import SECONDARY, base_of
from protocol import endpoints as ep
from protocol import stats as st
from runkeeper.cli import UsageError
from runkeeper.files import atomic_write

DOMAIN_TABLES = (("atari", "3a", "Atari-RAM"), ("grid", "3b", "Grid/Planning"), ("box2d", "3c", "Continuous"),
                 ("procgen", "3d", "Procgen"))
OTHER_TABLE = ("3e", "Other tasks (not in the paper)")
ENDPOINTS = ("steps_to_80", "final_score", "stability")
FAMILIES = ("paper", "full")
# Sec. VI names one primary pair per domain: DQN's on Atari, A2C's on the grid tasks, PPO's on
# Procgen's pixels, SAC's on continuous control
PRIMARY_BASE = {"atari": "dqn", "grid": "a2c", "procgen": "ppo", "box2d": "sac"}
BASE_ORDER = ("dqn", "a2c", "ppo", "sac")
# registry names that are one task of the paper (predicates/box2d.py: Table 3c's SAC pair on LunarLander)
PAPER_TASK = {"LunarLanderContinuous-v2": "LunarLander-v2"}
MIN_SEEDS = 5              # fewer seeds per method: a warning
SCALE_FRACTION = 0.1       # |base final mean| below this share of the task's return range: no relative change
SIGNIFICANCE = 0.05
PROFILE_POINTS = 31
CURVE_POINTS = 21          # IQM curves on 0%, 5%, ..., 100% of each run's budget
THRESHOLD_LABEL = "threshold: s0 + 80% of the gain (plateau - s0)"
BAND_LABEL = "band: 95% bootstrap CI of the seed mean"


# --------------------------------------------------------------------------------------------
# Atomic output
# --------------------------------------------------------------------------------------------

def write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda fh: fh.write(text.encode()))


def write_csv(path: Path, rows: Sequence[dict], columns: Sequence[str] | None = None) -> None:
    columns = list(columns or (rows[0].keys() if rows else []))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _csv_value(r.get(k, "")) for k in columns})
    write_text(path, buf.getvalue())


def _csv_value(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(v) else repr(float(v))
    return v


def _fmt(v: Any, digits: int = 1) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            return "n/a"
        if v != 0 and abs(v) < 10 ** -digits:
            return f"{v:.2g}"
        return f"{v:.{digits}f}"
    return str(v)


def markdown(rows: Sequence[dict], columns: Sequence[str], digits: dict[str, int] | None = None) -> str:
    digits = digits or {}
    out = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_fmt(r.get(c, ""), digits.get(c, 1)) for c in columns) + " |")
    return "\n".join(out) + "\n"


def _save_fig(fig, path: Path) -> None:
    # no timestamp in the PNG, so that a figure too is the same file for the same folders
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110, bbox_inches="tight",
                                              metadata={"Software": None}))


# --------------------------------------------------------------------------------------------
# Who is compared with whom
# --------------------------------------------------------------------------------------------

def parent_of(method: str) -> str:
    """The baseline whose threshold a method is measured against: h-X and h-X+tag -> X,
    pbrs-ppo / rnd-ppo -> ppo, a base algorithm -> itself."""
    return base_of(method.partition("+")[0])


def kind_of(method: str) -> str | None:
    """'pair' (an untagged H-variant), 'pbrs-ppo', 'rnd-ppo', 'ablation', 'stress', or None (a base)."""
    algo, _, tag = method.partition("+")
    if tag.startswith("corrupt"):
        return "stress"
    if tag:
        return "ablation"
    if algo.startswith("h-"):
        return "pair"
    if algo in SECONDARY:
        return algo
    return None


def paper_task(task: str) -> str:
    return PAPER_TASK.get(task, task)


def ablation_axis(tag: str) -> tuple[str, float] | None:
    """'beta0.25' -> ('beta0', 0.25), 'lam1' -> ('lam', 1.0), anything else -> None."""
    for prefix, axis in (("beta", "beta0"), ("lam", "lam")):
        if tag.startswith(prefix):
            try:
                return axis, float(tag[len(prefix):])
            except ValueError:
                return None
    return None


def pct_change(base: float, new: float, lower_is_better: bool) -> float:
    if not (math.isfinite(base) and math.isfinite(new)) or base == 0:
        return float("nan")
    return (base - new) / abs(base) * 100 if lower_is_better else (new - base) / abs(base) * 100


def _finite(x) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return x[np.isfinite(x)]


def _iqr(x) -> float:
    x = _finite(x)
    return float(np.subtract(*np.percentile(x, [75, 25]))) if len(x) else float("nan")


def _se(x) -> float:
    x = _finite(x)
    return float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


def _median(x) -> float:
    x = _finite(x)
    return float(np.median(x)) if len(x) else float("nan")


def _mean(x) -> float:
    x = _finite(x)
    return float(np.mean(x)) if len(x) else float("nan")


def _steps_reduction(b, h, axis=-1):
    mb = np.median(b, axis=axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (mb - np.median(h, axis=axis)) / mb * 100


def _final_change(b, h, axis=-1):
    mb = np.mean(b, axis=axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (np.mean(h, axis=axis) - mb) / np.abs(mb) * 100


def _stab_reduction(b, h, axis=-1):
    sb = st.cv(b, axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (sb - st.cv(h, axis)) / sb * 100


def small_scale(base_mean: float, return_range: float) -> bool:
    """True when |base mean| is below SCALE_FRACTION of the task's observed return range: then a
    change relative to the base mean (Δfinal%, and stability's std/|mean|) says more about how close
    the base ended to zero than about the methods (a base at 0.89 on a -21..21 task gave +2079%)."""
    if not math.isfinite(base_mean):
        return False
    if not math.isfinite(return_range) or return_range <= 0:
        return base_mean == 0
    return abs(base_mean) < SCALE_FRACTION * return_range


def compare(task: str, domain: str, base: str, method: str, kind: str, rows_b: list[dict], rows_h: list[dict],
            n_boot: int = st.N_BOOT, return_range: float = float("nan")) -> dict:
    """Every statistic of one comparison (one row of comparisons.csv).

    Only finite per-run values enter; ``n_base`` / ``n_h`` are the runs used.  ``return_range`` is the
    spread of all evaluation returns of both methods on the task (the scale check of ``small_scale``).
    """
    by_b = {r["seed"]: r for r in rows_b}
    by_h = {r["seed"]: r for r in rows_h}
    common = sorted(set(by_b) & set(by_h))
    out: dict[str, Any] = {"task": task, "paper_task": paper_task(task), "domain": domain, "kind": kind,
                           "family": kind, "primary": False, "base": base, "method": method,
                           "pair": f"{base.upper()}→{method.upper()}", "n_base": len(rows_b), "n_h": len(rows_h),
                           "n_paired": len(common), "return_range": return_range}
    notes = []
    if set(by_b) != set(by_h):
        notes.append(f"seeds differ (base {sorted(by_b)}, {method} {sorted(by_h)}): Welch/bootstrap use all, "
                     f"Wilcoxon the {len(common)} common seeds")
    for key, lower in (("steps_to_80", True), ("final_score", False)):
        short = "steps" if key == "steps_to_80" else "final"
        b = _finite([r[key] for r in rows_b])
        h = _finite([r[key] for r in rows_h])
        if len(b) != len(rows_b) or len(h) != len(rows_h):
            notes.append(f"{key}: {len(rows_b) - len(b)} base and {len(rows_h) - len(h)} {method} value(s) "
                         "not finite, left out")
        pb = np.array([by_b[s][key] for s in common], dtype=float)
        ph = np.array([by_h[s][key] for s in common], dtype=float)
        ok = np.isfinite(pb) & np.isfinite(ph)
        pb, ph = pb[ok], ph[ok]
        out.update({f"n_base_{short}": len(b), f"n_h_{short}": len(h),
                    f"base_{short}_median": _median(b), f"h_{short}_median": _median(h),
                    f"base_{short}_iqr": _iqr(b), f"h_{short}_iqr": _iqr(h),
                    f"base_{short}_mean": _mean(b), f"h_{short}_mean": _mean(h),
                    f"base_{short}_se": _se(b), f"h_{short}_se": _se(h),
                    f"g_{short}": st.hedges_g(b, h)})
        out[f"g_{short}_lo"], out[f"g_{short}_hi"] = st.hedges_g_ci(b, h, n_resamples=n_boot)
        out[f"p_welch_{short}"] = st.welch_p(b, h)
        out[f"p_wilcoxon_{short}"] = st.wilcoxon_p(pb, ph)
        out[f"paired_diff_{short}_lo"], out[f"paired_diff_{short}_hi"] = st.bootstrap_ci(
            np.mean, ph - pb, n_resamples=n_boot) if len(pb) > 1 else (float("nan"), float("nan"))
        if key == "steps_to_80":
            out["d_steps_pct"] = pct_change(_median(b), _median(h), lower_is_better=True)
            out["d_steps_abs"] = _median(b) - _median(h)
            out["d_steps_lo"], out["d_steps_hi"] = st.bootstrap_ci(_steps_reduction, b, h, n_resamples=n_boot)
            out["p_improve_steps"] = st.probability_of_improvement(b, h, higher_is_better=False)
        else:
            out["d_final_pct"] = pct_change(_mean(b), _mean(h), lower_is_better=False)
            out["d_final_abs"] = _mean(h) - _mean(b)
            out["d_final_lo"], out["d_final_hi"] = st.bootstrap_ci(_final_change, b, h, n_resamples=n_boot)
            out["p_improve_final"] = st.probability_of_improvement(b, h, higher_is_better=True)
    fb = _finite([r["final_score"] for r in rows_b])
    fh = _finite([r["final_score"] for r in rows_h])
    out["base_stab"], out["h_stab"] = ep.stability(fb), ep.stability(fh)
    out["d_stab_pct"] = pct_change(out["base_stab"], out["h_stab"], lower_is_better=True)
    out["d_stab_lo"], out["d_stab_hi"] = st.bootstrap_ci(_stab_reduction, fb, fh, n_resamples=n_boot)
    out["p_perm_stab"] = st.stability_p(fb, fh, n_resamples=n_boot)
    out["small_scale"] = small_scale(out["base_final_mean"], return_range)
    if out["small_scale"]:
        for k in ("d_final_pct", "d_final_lo", "d_final_hi", "d_stab_pct", "d_stab_lo", "d_stab_hi"):
            out[k] = float("nan")
        notes.append(f"|base final mean| {abs(out['base_final_mean']):.3g} < {SCALE_FRACTION:g} x the task's return "
                     f"range {return_range:.3g}: relative final and stability changes not meaningful (n/a); "
                     f"absolute final change {out['d_final_abs']:.3g}")
    out["notes"] = "; ".join(notes)
    return out


def improved(c: dict, key: str) -> bool:
    """Whether the H-variant's side is the better one on an endpoint (from the raw numbers, so that
    a Δ% written n/a still has a direction)."""
    if key == "d_steps_pct":
        return c["h_steps_median"] < c["base_steps_median"]
    if key == "d_final_pct":
        return c["h_final_mean"] > c["base_final_mean"]
    return c["h_stab"] < c["base_stab"]


def choose_primary(comps: list[dict]) -> None:
    """Mark the primary pair of each (paper) task in place: Sec. VI's base for the task's domain if
    that pair was run, otherwise the first of dqn, a2c, ppo, sac, then the first base by name."""
    by_task = defaultdict(list)
    for c in comps:
        if c["kind"] == "pair":
            by_task[c["paper_task"]].append(c)
    for t in sorted(by_task):
        cs = by_task[t]

        def rank(c):
            pref = PRIMARY_BASE.get(c["domain"])
            order = BASE_ORDER.index(c["base"]) if c["base"] in BASE_ORDER else len(BASE_ORDER)
            return (c["base"] != pref, order, c["base"], c["task"])
        min(cs, key=rank)["primary"] = True


def assign_families(comps: list[dict], family: str = "paper") -> None:
    """The Holm family of each comparison (in place): see the module docstring."""
    for c in comps:
        if c["kind"] == "pair":
            c["family"] = "all pairs" if family == "full" else ("primary" if c["primary"] else "other pairs")
        else:
            c["family"] = c["kind"]


ADJUSTED = {"p_welch_steps": "holm_p_steps", "p_welch_final": "holm_p_final", "p_perm_stab": "holm_p_stab",
            "p_wilcoxon_steps": "adj_p_wilcoxon_steps", "p_wilcoxon_final": "adj_p_wilcoxon_final"}


def adjust(comparisons: list[dict]) -> dict[str, dict]:
    """Holm–Bonferroni within each family, over its comparisons x 3 endpoints (in place).

    Returns, per family, the number of comparisons and of tests (m, the finite p-values) for the
    Welch/permutation column and for the Wilcoxon column, and the largest number of paired seeds.
    """
    fams = defaultdict(list)
    for c in comparisons:
        fams[c["family"]].append(c)
    info = {}
    for name in sorted(fams):
        fam = fams[name]
        ms = {}
        for test, cols in (("welch", ("p_welch_steps", "p_welch_final", "p_perm_stab")),
                           ("wilcoxon", ("p_wilcoxon_steps", "p_wilcoxon_final", "p_perm_stab"))):
            ps = [c[col] for c in fam for col in cols]
            adj = st.holm(ps)
            ms[test] = int(np.isfinite(np.asarray(ps, dtype=float)).sum())
            for i, c in enumerate(fam):
                for k, col in enumerate(cols):
                    if test == "wilcoxon" and col == "p_perm_stab":
                        continue
                    c[ADJUSTED[col]] = float(adj[3 * i + k])
        info[name] = {"comparisons": len(fam), "m": ms["welch"], "m_wilcoxon": ms["wilcoxon"],
                      "n_paired": max(c["n_paired"] for c in fam)}
    for c in comparisons:
        c["holm_m"] = info[c["family"]]["m"]
    return info


def wilcoxon_floor_note(family: str, info: dict) -> str:
    """Say whether a Holm-adjusted Wilcoxon p can reach 0.05 in this family at all."""
    n, m = info["n_paired"], info["m_wilcoxon"]
    if n < 2 or m == 0:
        return ""
    floor = 2.0 / 2 ** n                      # all n differences of one sign: the exact test's smallest p
    if m * floor >= SIGNIFICANCE:
        return (f"with n = {n} paired seeds the smallest exact two-sided Wilcoxon p is 2/2^{n} = {floor:.3g}; "
                f"Holm over m = {m} makes the smallest adjusted p at least {min(1.0, m * floor):.3g}, so no Holm-adjusted "
                f"Wilcoxon p in the family '{family}' can fall below {SIGNIFICANCE:g}")
    return (f"with n = {n} paired seeds the smallest exact two-sided Wilcoxon p is {floor:.3g} "
            f"(x m = {m}: {m * floor:.3g})")


def family_caption(name: str, info: dict) -> str:
    what = {"primary": "the primary family: each task's primary pair x 3 endpoints (Sec. VI)",
            "other pairs": "the pairs that are not their task's primary pair x 3 endpoints",
            "all pairs": "every pair x 3 endpoints (the full family)",
            "pbrs-ppo": "PBRS-PPO vs PPO x 3 endpoints (secondary)", "rnd-ppo": "RND-PPO vs PPO x 3 endpoints (secondary)",
            "ablation": "each ablation vs its base x 3 endpoints", "stress": "corrupted vs clean H-variant x 3 endpoints"}
    return f"Holm family '{name}', m = {info['m']} tests ({what.get(name, name)})"


# --------------------------------------------------------------------------------------------
# Aggregates over pairs: a bootstrap of the runs within each task and method
# --------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------------

TABLE3_COLS = ["task", "pair", "base_steps_median", "h_steps_median", "d_steps_pct", "base_final_mean",
               "h_final_mean", "d_final_pct", "base_stab", "h_stab", "d_stab_pct", "holm_p_steps", "holm_p_final",
               "holm_p_stab", "d_final_abs", "n_base", "n_h", "family_m"]
TABLE3_HEAD = ["Task", "Pair", "Base steps80 med", "H steps80 med", "ΔSteps80 %", "Final mean, base",
               "Final mean, H", "ΔFinal %", "Stab, base", "Stab, H", "ΔStab %", "Holm p steps", "Holm p final",
               "Holm p stab", "ΔFinal abs", "n base", "n H", "Holm family (m)"]
DETAIL_COLS = ["family", "holm_m", "primary", "kind", "task", "paper_task", "domain", "base", "method", "n_base", "n_h",
               "n_paired", "n_base_steps", "n_h_steps", "n_base_final", "n_h_final",
               "base_steps_median", "base_steps_iqr", "h_steps_median", "h_steps_iqr", "base_steps_mean", "base_steps_se",
               "h_steps_mean", "h_steps_se", "d_steps_pct", "d_steps_abs", "d_steps_lo", "d_steps_hi", "g_steps",
               "g_steps_lo", "g_steps_hi", "p_welch_steps", "p_wilcoxon_steps", "holm_p_steps", "adj_p_wilcoxon_steps",
               "paired_diff_steps_lo", "paired_diff_steps_hi", "p_improve_steps",
               "base_final_median", "base_final_iqr", "h_final_median", "h_final_iqr", "base_final_mean", "base_final_se",
               "h_final_mean", "h_final_se", "d_final_pct", "d_final_abs", "d_final_lo", "d_final_hi", "g_final",
               "g_final_lo", "g_final_hi", "p_welch_final", "p_wilcoxon_final", "holm_p_final", "adj_p_wilcoxon_final",
               "paired_diff_final_lo", "paired_diff_final_hi", "p_improve_final",
               "base_stab", "h_stab", "d_stab_pct", "d_stab_lo", "d_stab_hi", "p_perm_stab", "holm_p_stab",
               "return_range", "small_scale", "notes"]
PER_RUN_COLS = ["task", "domain", "method", "algo", "tag", "seed", "steps_to_80", "crossed", "threshold",
                "final_score", "budget", "budget_used", "early_stopped", "evaluations", "wall_s", "cpu_s", "gpu_hours",
                "status", "path"]
TESTS_HEAD = ["Family", "Task", "Pair", "n base", "n H", "n paired", "p Welch steps", "adj p steps",
              "p Wilcoxon steps", "adj p Wilcoxon steps", "p Welch final", "adj p final", "p Wilcoxon final",
              "adj p Wilcoxon final", "p perm stab", "adj p stab"]
ABLATION_HEAD = ["Task", "Pair", "Variant", "Method", "n", "Steps80 med", "ΔSteps80 %", "Final mean", "ΔFinal %",
                 "ΔFinal abs", "Stab", "ΔStab %", "Holm p steps", "Holm p final", "Holm p stab", "Holm family (m)"]


VS_PAPER_COLS = ["task", "pair", "n_base", "n_h"] + [f"{k}{x}" for k in ("d_steps_pct", "d_final_pct", "d_stab_pct")
                                                   for x in ("", "_lo", "_hi", "_adj_p", "_paper")] + ["paper_figure"]
VS_PAPER_MD = ["Task", "Pair", "n", "ΔSteps80 % [95% CI]", "adj p", "paper", "ΔFinal % [95% CI]", "adj p ",
               "paper ", "ΔStab % [95% CI]", "adj p  ", "paper  ", "paper's figure"]


def vs_paper_rows(pairs: Iterable[dict]) -> list[dict]:
    """One row per measured pair: its three Δ% with CIs and adjusted p beside the paper's numbers."""
    from protocol.paper_numbers import paper_figure
    rows = []
    for c in sorted(pairs, key=lambda c: (c["task"], c["pair"])):
        what, deltas, paper_p = paper_figure(c["task"], c["pair"], c["domain"])
        row = {"task": c["task"], "pair": c["pair"], "n_base": c["n_base"], "n_h": c["n_h"], "paper_figure": what,
               "Task": c["task"], "Pair": c["pair"], "n": f"{c['n_base']}/{c['n_h']}", "paper's figure": what}
        for k, (key, adj, lo, hi) in enumerate((("d_steps_pct", "holm_p_steps", "d_steps_lo", "d_steps_hi"),
                                                ("d_final_pct", "holm_p_final", "d_final_lo", "d_final_hi"),
                                                ("d_stab_pct", "holm_p_stab", "d_stab_lo", "d_stab_hi"))):
            row.update({key: c[key], f"{key}_lo": c[lo], f"{key}_hi": c[hi], f"{key}_adj_p": c[adj],
                        f"{key}_paper": deltas[k]})
            sp = " " * k
            row[("ΔSteps80 % [95% CI]", "ΔFinal % [95% CI]", "ΔStab % [95% CI]")[k]] = (
                f"{_fmt(c[key])} [{_fmt(c[lo])}, {_fmt(c[hi])}]")
            row[f"adj p{sp}"] = _fmt(c[adj], 3)
            row[f"paper{sp}"] = _fmt(deltas[k]) + (f" (p {paper_p[k]:.1f})" if paper_p is not None else "")
        rows.append(row)
    return rows


def _table3_rows(comps: Iterable[dict]) -> list[dict]:
    rows = []
    for c in comps:
        r = {h: c.get(k, "") for k, h in zip(TABLE3_COLS, TABLE3_HEAD)}
        r["Holm family (m)"] = f"{c['family']} ({c['holm_m']})"
        for k in ("Base steps80 med", "H steps80 med"):
            r[k] = r[k] / 1000 if isinstance(r[k], float) else r[k]     # k steps, as in the paper's tables
        rows.append(r)
    return rows


def _pct_digits(cols: Sequence[str]) -> dict[str, int]:
    return {c: (3 if c.startswith(("Adj p", "adj p", "Holm p", "p ", "Stab")) else
                2 if "final" in c.lower() else 1) for c in cols}


def _families_text(info: dict[str, dict], names: Iterable[str]) -> str:
    return "; ".join(family_caption(n, info[n]) for n in names if n in info)


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--report-out: {str(out)!r} is a file; give a folder for the tables and figures "
                         "(it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--report-out: cannot create the folder {str(out)!r} ({exc.strerror or exc}); "
                         "give a writable folder") from None


def build(runs_dir: str | Path, out_dir: str | Path | None = None, n_boot: int = st.N_BOOT,
          figures: bool = True, family: str = "paper") -> dict:
    """Write every table and figure; return {"out", "files", "left_out", "notes", "comparisons", "families"}."""
    if family not in FAMILIES:
        raise UsageError(f"--family: expected one of {', '.join(FAMILIES)}, got {family!r} (paper: each task's "
                         "primary pair x 3 endpoints, as Sec. VI; full: every pair x 3 endpoints)")
    if int(n_boot) < 100:
        raise UsageError(f"--n-boot: expected at least 100 bootstrap resamples, got {n_boot}")
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        what = "is a file, not a folder" if runs_dir.exists() else "no such folder"
        raise UsageError(f"--report: {what} {str(runs_dir)!r}; give the --out folder of a grid")
    out = Path(out_dir) if out_dir else runs_dir / "report"
    if out.exists() and not out.is_dir():
        _check_out(out)
    runs, left_out = ep.discover(runs_dir)
    runs, short, notes = ep.screen_lengths(runs)
    left_out += short
    for r in runs:
        left_out += [f"{r.label}: {d}; that evaluation left out" for d in r.dropped]
    if not runs:
        raise UsageError(f"--report: no finished run (a <task>/<algo>/seed<k>/summary.json with status 'finished') "
                         f"under {str(runs_dir)!r}"
                         + (f"; {len(left_out)} folder(s) left out, e.g. {left_out[0]}" if left_out else ""))
    _check_out(out)
    groups: dict[tuple[str, str], list[ep.RunRecord]] = defaultdict(list)
    for r in runs:
        groups[(r.task, r.method)].append(r)
    for k in groups:
        groups[k].sort(key=lambda r: r.seed)
    groups = dict(sorted(groups.items()))

    # ---- thresholds from each task's baselines, then the per-run endpoints -------------------
    thresholds: dict[tuple[str, str], ep.Threshold] = {}
    for (task, method), rs in groups.items():
        if parent_of(method) == method:
            thr = thresholds[(task, method)] = ep.baseline_threshold(rs)
            if thr.degenerate:
                notes.append(f"{task}: the baseline {method} never improved on its first evaluation "
                             f"(plateau {thr.plateau:.3g} <= s0 {thr.s0:.3g}); steps to 80% are not informative")
    per_run, by_group = [], {}
    for (task, method), rs in groups.items():
        thr = thresholds.get((task, parent_of(method)))
        if thr is None:
            left_out.append(f"{task}/{method}: no run of its baseline {parent_of(method)} on {task}; steps to 80% "
                            "left out and no comparison made")
        rows = []
        for r in rs:
            row = ep.run_endpoints(r, thr)
            args = r.config.get("args", {}) if isinstance(r.config.get("args", {}), dict) else {}
            row["gpu_hours"] = row["wall_s"] / 3600 if str(args.get("device", "cpu")).startswith("cuda") else float("nan")
            rows.append(row)
        per_run += rows
        by_group[(task, method)] = rows
    files: list[str] = []

    def save_table(name: str, rows: list[dict], cols: Sequence[str], title: str, md_cols=None, digits=None) -> str:
        write_csv(out / f"{name}.csv", rows, cols)
        files.append(str(out / f"{name}.csv"))
        md = f"### {title}\n\n" + (markdown(rows, md_cols or cols, digits) if rows else "_no rows_\n")
        write_text(out / f"{name}.md", md)
        files.append(str(out / f"{name}.md"))
        return md

    save_table("per_run", per_run, PER_RUN_COLS, "Per run (the runs used)")

    # ---- comparisons -----------------------------------------------------------------------
    def return_range(task, *methods):
        vals = np.concatenate([r.returns for m in methods for r in groups.get((task, m), [])])
        return float(np.ptp(vals)) if len(vals) else float("nan")

    comps = []
    for (task, method), rows in by_group.items():
        kind = kind_of(method)
        if kind is None:
            if (task, f"h-{method}") not in groups:
                notes.append(f"{task}: {method} has no H-variant h-{method} among the runs; no row for that pair")
            continue
        base = method.partition("+")[0] if kind == "stress" else parent_of(method)
        if (task, base) not in by_group or (task, parent_of(method)) not in thresholds:
            if kind == "stress":
                left_out.append(f"{task}/{method}: no clean {base} runs; Delta_robust left out")
            continue
        c = compare(task, rows[0]["domain"], base, method, kind, by_group[(task, base)], rows, n_boot,
                    return_range(task, base, method))
        comps.append(c)
        for m, n in ((base, c["n_base"]), (method, c["n_h"])):
            if n < MIN_SEEDS:
                notes.append(f"{task}/{m}: {n} seed(s) used (< {MIN_SEEDS}); the effects, CIs and tests of "
                             f"{c['pair']} rest on very few runs")
        bb = {r["budget"] for r in by_group[(task, base)]}
        bh = {r["budget"] for r in rows}
        if bb != bh:
            notes.append(f"{task} {c['pair']}: budgets differ (base {sorted(bb)}, {method} {sorted(bh)}); "
                         "the pair is not matched in training budget")
        if c["small_scale"]:
            notes.append(f"{task} {c['pair']}: the base final mean {c['base_final_mean']:.3g} is within "
                         f"{SCALE_FRACTION:.0%} of the task's return range ({c['return_range']:.3g}) from zero, so "
                         f"relative changes are not meaningful: ΔFinal % and ΔStab % are written n/a and the "
                         f"absolute change ΔFinal abs = {c['d_final_abs']:+.3g} is reported")
    notes = list(dict.fromkeys(notes))          # each warning once
    choose_primary(comps)
    assign_families(comps, family)
    fam_info = adjust(comps)
    write_csv(out / "comparisons.csv", comps, DETAIL_COLS)
    files.append(str(out / "comparisons.csv"))

    pairs = [c for c in comps if c["kind"] == "pair"]
    primary = [c for c in pairs if c["primary"]]
    tasks = sorted({c["paper_task"] for c in pairs})
    pair_fams = [n for n in ("primary", "other pairs", "all pairs") if n in fam_info]
    md_parts = ["# Report\n", f"Runs folder: `{runs_dir}`; {len(runs)} runs used ({len(left_out)} left out, listed "
                f"at the end), {len(groups)} (task, method) groups; bootstrap resamples: {n_boot}.\n",
                "Readings (README, 'Deviations and readings', rows Sec. V-D and Sec. VI): the threshold of a task is s0 + 80% of the gain "
                "(plateau - s0) of its baseline's seed-mean curve, s0 its first evaluation and the plateau the mean "
                "of its trailing moving average (window 10% of the evaluations) over the last 10% of the "
                "evaluations; steps to 80% is each run's first crossing, interpolated, or the full budget.\n",
                "Sign convention: a positive Δ% means the H-variant is better (fewer steps, higher final "
                "score, lower std/|mean|). Adjusted p: Holm–Bonferroni within each family over "
                "comparisons x 3 endpoints (Welch for steps/final, permutation test for stability); "
                f"families: {_families_text(fam_info, sorted(fam_info)) or 'none'}. "
                "Steps in thousands of agent steps.\n"]

    # ---- Table 2: aggregate ----------------------------------------------------------------
    cis = table2_intervals(pairs, by_group, n_boot)
    t2 = []
    for key, name in (("d_steps_pct", "Steps to 80% reduction (median)"), ("d_final_pct", "Final score improvement (median)"),
                      ("d_stab_pct", "Stability reduction (median)")):
        vals = _finite([c[key] for c in pairs])
        adj = {"d_steps_pct": "holm_p_steps", "d_final_pct": "holm_p_final", "d_stab_pct": "holm_p_stab"}[key]
        sig_tasks = sorted({c["paper_task"] for c in primary if c.get(adj, 1.0) < SIGNIFICANCE and improved(c, key)})
        lo, hi = cis.get(key, (float("nan"), float("nan")))
        t2.append({"Metric": name, "Value": float(np.median(vals)) if len(vals) else float("nan"),
                   "CI low (95%)": lo, "CI high (95%)": hi, "Unit": "%", "Pairs": len(vals),
                   "Tasks significant (primary pair, adj p < 0.05)": f"{len(sig_tasks)}/{len({c['paper_task'] for c in primary})}"})
    m_primary = sum(fam_info[n]["m"] for n in ("primary", "all pairs") if n in fam_info)
    md_parts.append(save_table(
        "table2_aggregate", t2, list(t2[0]),
        f"Table 2 — Aggregate over {len(pairs)} pairs on {len(tasks)} tasks (median of the per-pair Δ%; 95% CI from "
        f"{n_boot} bootstrap resamples of the runs within each task and method; Pairs: the pairs whose Δ% is defined). "
        f"Significance is counted per task: its primary pair improves with Holm-adjusted p < 0.05, Holm over m = "
        f"{m_primary} tests ({_families_text(fam_info, [n for n in ('primary', 'all pairs') if n in fam_info]) or 'no pairs'})"))

    # ---- Table 3: domains; Tables 3a-3e: per task and pair -----------------------------------
    t3 = []
    for dom in sorted({c["domain"] for c in pairs}):
        cs = [c for c in pairs if c["domain"] == dom]
        row = {"Domain": dict((d, n) for d, _, n in DOMAIN_TABLES).get(dom, dom),
               "Tasks": len({c["paper_task"] for c in cs}), "Pairs": len(cs)}
        for k, lab in (("d_steps_pct", "Steps Δ%"), ("d_final_pct", "Final Δ%"), ("d_stab_pct", "Stability Δ%")):
            v = _finite([c[k] for c in cs])
            row[lab] = float(np.median(v)) if len(v) else float("nan")
            row[f"{lab} pairs"] = len(v)
        t3.append(row)
    if t3:
        md_parts.append(save_table("table3_domains", t3, list(t3[0]), "Table 3 — Domain summary (medians over the "
                                   "pairs whose Δ% is defined; '... pairs' says how many)"))
    known = {d for d, _, _ in DOMAIN_TABLES}
    cap3 = _families_text(fam_info, pair_fams)
    for dom, num, title in DOMAIN_TABLES + ((None,) + OTHER_TABLE,):
        cs = [c for c in pairs if (c["domain"] == dom if dom else c["domain"] not in known)]
        if cs:
            md_parts.append(save_table(f"table{num}", _table3_rows(cs), TABLE3_HEAD, f"Table {num} — {title}; {cap3}",
                                       digits=_pct_digits(TABLE3_HEAD)))
    if pairs:
        md_parts.append(save_table("table_vs_paper", vs_paper_rows(pairs), VS_PAPER_COLS,
                                   "Measured beside the paper — each pair's Δ% with its 95% CI (bootstrap over "
                                   f"the runs) and Holm-adjusted p ({cap3}), next to the paper's figure for the same "
                                   "pair (Tables 3a-3d), its larger task, or its domain median / aggregate "
                                   "(protocol/paper_numbers.py)", md_cols=VS_PAPER_MD))
    for kind, title in (("pbrs-ppo", "Secondary: PBRS-PPO vs PPO"), ("rnd-ppo", "Secondary: RND-PPO vs PPO"),
                        ("ablation", "Ablations (each variant vs the base algorithm)")):
        cs = [c for c in comps if c["kind"] == kind]
        if cs:
            rows = _table3_rows(cs)
            for r, c in zip(rows, cs):
                r["Pair"] = f"{c['base']}→{c['method']}"
            md_parts.append(save_table(f"table_{kind.replace('-', '_')}", rows, TABLE3_HEAD,
                                       f"{title}; {_families_text(fam_info, [kind])}", digits=_pct_digits(TABLE3_HEAD)))

    # ---- the tests, family by family (where the Wilcoxon columns are printed) ---------------
    test_rows, test_md = [], []
    for name in sorted(fam_info):
        rows = [{"Family": name, "Task": c["task"], "Pair": f"{c['base']}→{c['method']}", "n base": c["n_base"],
                 "n H": c["n_h"], "n paired": c["n_paired"], "p Welch steps": c["p_welch_steps"],
                 "adj p steps": c["holm_p_steps"], "p Wilcoxon steps": c["p_wilcoxon_steps"],
                 "adj p Wilcoxon steps": c["adj_p_wilcoxon_steps"], "p Welch final": c["p_welch_final"],
                 "adj p final": c["holm_p_final"], "p Wilcoxon final": c["p_wilcoxon_final"],
                 "adj p Wilcoxon final": c["adj_p_wilcoxon_final"], "p perm stab": c["p_perm_stab"],
                 "adj p stab": c["holm_p_stab"]} for c in comps if c["family"] == name]
        test_rows += rows
        note = wilcoxon_floor_note(name, fam_info[name])
        test_md.append(f"#### {family_caption(name, fam_info[name])}\n\n" + (f"Note: {note}.\n\n" if note else "")
                       + markdown(rows, TESTS_HEAD, _pct_digits(TESTS_HEAD)))
    write_csv(out / "table_tests.csv", test_rows, TESTS_HEAD)
    tests_md = "### Tests and their Holm families (Welch and Wilcoxon side by side)\n\n" + "\n".join(test_md)
    write_text(out / "table_tests.md", tests_md)
    files += [str(out / "table_tests.csv"), str(out / "table_tests.md")]
    md_parts.append(tests_md)

    # ---- ablations per task and pair: none / HP only / HR only / HP+HR -------------------------
    by_method = {(c["task"], c["method"], c["base"]): c for c in comps}
    abl_rows, abl_md = [], []
    for c in pairs:
        h = c["method"]
        hr = f"{h}+hr-only" if (c["task"], f"{h}+hr-only") in groups else (
            "pbrs-ppo" if c["base"] == "ppo" and (c["task"], "pbrs-ppo") in groups else None)
        variants = (("none (the base)", c["base"]), ("HP only", f"{h}+hp-only"), ("HR only", hr), ("HP+HR", h))
        rows = []
        for label, m in variants:
            row = {"Task": c["task"], "Pair": c["pair"], "Variant": label, "Method": m or "not run"}
            if m == c["base"]:
                row.update({"n": c["n_base"], "Steps80 med": c["base_steps_median"] / 1000,
                            "Final mean": c["base_final_mean"], "Stab": c["base_stab"]})
            elif m and (c["task"], m, c["base"]) in by_method:
                v = by_method[(c["task"], m, c["base"])]
                row.update({"n": v["n_h"], "Steps80 med": v["h_steps_median"] / 1000, "ΔSteps80 %": v["d_steps_pct"],
                            "Final mean": v["h_final_mean"], "ΔFinal %": v["d_final_pct"], "ΔFinal abs": v["d_final_abs"],
                            "Stab": v["h_stab"], "ΔStab %": v["d_stab_pct"], "Holm p steps": v["holm_p_steps"],
                            "Holm p final": v["holm_p_final"], "Holm p stab": v["holm_p_stab"],
                            "Holm family (m)": f"{v['family']} ({v['holm_m']})"})
            else:
                row["Method"] = "not run"
            rows.append(row)
        abl_rows += rows
        abl_md.append(f"#### {c['task']} {c['pair']}\n\n" + markdown(rows, ABLATION_HEAD, _pct_digits(ABLATION_HEAD)))
    if abl_rows:
        write_csv(out / "table_ablation_matrix.csv", abl_rows, ABLATION_HEAD)
        text = ("### Ablations per task and pair (Sec. IV-G): none = the base, HP only = h-X+hp-only (--lam 0), "
                "HR only = h-X+hr-only (--beta0 0) where run, else PBRS-PPO for a PPO pair, HP+HR = h-X; Δ against the "
                "base; each adjusted p from the family named beside it\n\n" + "\n".join(abl_md))
        write_text(out / "table_ablation_matrix.md", text)
        files += [str(out / "table_ablation_matrix.csv"), str(out / "table_ablation_matrix.md")]
        md_parts.append(text)

    # ---- the stress test (Sec. VIII-A) -----------------------------------------------------
    stress = [c for c in comps if c["kind"] == "stress"]
    if stress:
        rows = [{"Task": c["task"], "Clean": c["base"], "Corrupt": c["method"], "n clean": c["n_base"],
                 "n corrupt": c["n_h"],
                 "Clean steps80 med (k)": c["base_steps_median"] / 1000, "Corrupt steps80 med (k)": c["h_steps_median"] / 1000,
                 "Δrobust steps %": pct_change(c["base_steps_median"], c["h_steps_median"], lower_is_better=False),
                 "Clean final mean": c["base_final_mean"], "Corrupt final mean": c["h_final_mean"],
                 "Δrobust final %": float("nan") if c["small_scale"] else
                 pct_change(c["base_final_mean"], c["h_final_mean"], lower_is_better=False),
                 "Δrobust final abs": c["d_final_abs"],
                 "Holm p steps": c["holm_p_steps"], "Holm p final": c["holm_p_final"]} for c in stress]
        md_parts.append(save_table("table_robustness", rows, list(rows[0]),
                                   "Robustness (Sec. VIII-A): Δrobust = (corrupt - clean)/|clean| x 100%; "
                                   f"for steps a positive value means slower; {_families_text(fam_info, ['stress'])}",
                                   digits={"Holm p steps": 3, "Holm p final": 3}))

    # ---- robust aggregates (rliable's method) ----------------------------------------------
    norm = _normalised(pairs, thresholds, by_group, groups)
    aggregates: dict[str, Any] = {}
    if norm["final"]["base"]:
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
        md_parts.append(save_table(
            "robust_aggregates", rows, list(rows[0]),
            "Robust aggregates (rliable's method): scores normalised per pair as (score - s0)/(plateau - s0) of the "
            "baseline (1 = the baseline's plateau); strata = (task, pair); 95% CIs from "
            f"{n_boot} stratified bootstrap resamples (runs resampled within each stratum, each method on its own)"
            + (f"; left out (baseline never improved): {', '.join(norm['left_out'])}" if norm["left_out"] else ""),
            digits={"Value": 3, "CI low (95%)": 3, "CI high (95%)": 3}))
        # performance profiles and IQM sample-efficiency curves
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
        write_csv(out / "performance_profile.csv", prof_rows)
        write_csv(out / "iqm_curves.csv", curve_rows)
        files += [str(out / "performance_profile.csv"), str(out / "iqm_curves.csv")]
    elif pairs:
        notes.append("robust aggregates, performance profiles and IQM curves left out: no pair's baseline improved "
                     "on its first evaluation (nothing to normalise by)")

    # ---- overhead (Sec. IV-H) --------------------------------------------------------------
    ov = []
    wall = {k: _finite([r["wall_s"] for r in v]) for k, v in by_group.items()}
    cpu = {k: _finite([r["cpu_s"] for r in v]) for k, v in by_group.items()}

    def overhead(ours, theirs, method, base):
        if theirs is None or not len(theirs) or not len(ours) or method == base or _mean(theirs) <= 0:
            return float("nan")
        return (_mean(ours) - _mean(theirs)) / _mean(theirs) * 100

    for (task, method), w in wall.items():
        base = parent_of(method)
        gh = _finite([r["gpu_hours"] for r in by_group[(task, method)]])
        c = cpu[(task, method)]
        ov.append({"Task": task, "Method": method, "Runs": len(w), "Wall s mean": _mean(w),
                   "Wall s sd": float(np.std(w, ddof=1)) if len(w) > 1 else float("nan"),
                   "Overhead vs base %": overhead(w, wall.get((task, base)), method, base),
                   "CPU s mean": _mean(c) if len(c) else float("nan"), "CPU runs": len(c),
                   "CPU overhead vs base %": overhead(c, cpu.get((task, base)), method, base),
                   "GPU-hours mean": _mean(gh) if len(gh) else float("nan")})
    gpu_note = ("GPU-hours: wall-clock of runs with --device cuda (GPU-hours sampled by nvidia-smi are in the grid "
                "manifest)" if any(math.isfinite(r["gpu_hours"]) for r in per_run) else
                "no GPU: every run used the CPU, GPU-hours not applicable")
    cpu_all = _finite([r["cpu_s"] for r in per_run])
    wall_all = _finite([r["wall_s"] for r in per_run])
    md_parts.append(save_table("overhead", ov, list(ov[0]), f"Overhead (Sec. IV-H): wall-clock from first reset to "
                               f"final update, mean ± sd over seeds, and the CPU seconds of the run's process "
                               f"(summary.json cpu_s; the fairer figure when runs shared a loaded machine); "
                               f"{gpu_note}"))
    md_parts.append(f"Compute of the runs used: {len(per_run)} runs, {wall_all.sum() / 3600:.2f} wall-clock hours; "
                    f"{cpu_all.sum() / 3600:.2f} CPU-hours measured for the {len(cpu_all)} runs that record cpu_s"
                    + (f" (the other {len(per_run) - len(cpu_all)} ran before it was recorded)"
                       if len(cpu_all) < len(per_run) else "") + ".\n")

    # ---- figures ---------------------------------------------------------------------------
    if figures:
        figs, fig_notes = make_figures(out, groups, thresholds, comps, n_boot, aggregates)
        files += figs
        notes += fig_notes
        md_parts.append("### Figures\n\n" + "\n".join(f"![{Path(f).stem}]({Path(f).name})" for f in figs) + "\n"
                        + "".join(f"\n- {n}" for n in fig_notes) + ("\n" if fig_notes else ""))
    if left_out:
        md_parts.append("### Left out\n\n" + "\n".join(f"- {n}" for n in left_out) + "\n")
    if notes:
        md_parts.append("### Warnings\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    write_text(out / "report.md", "\n".join(md_parts))
    files.append(str(out / "report.md"))
    return {"out": str(out), "files": files, "left_out": left_out, "notes": notes, "comparisons": comps,
            "families": fam_info}


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

def _mean_band(values: np.ndarray, n_boot: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seed-mean curve and its 95% bootstrap percentile band, checkpoint by checkpoint."""
    mean = values.mean(axis=0)
    if values.shape[0] < 2:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.shape[0], (n_boot, values.shape[0]))
    boot = values[idx].mean(axis=1)           # [n_boot, T]
    return mean, np.quantile(boot, 0.025, axis=0), np.quantile(boot, 0.975, axis=0)


def _pct_text(v: float, p_adj: float) -> str:
    """'-12%**' or 'n/a' (never 'nan%'); stars only next to a number."""
    return f"{v:.0f}%{st.stars(p_adj)}" if math.isfinite(v) else "n/a"


def make_figures(out: Path, groups, thresholds, comps: list[dict], n_boot: int,
                 aggregates: dict | None = None) -> tuple[list[str], list[str]]:
    """Draw the figures; return (files, notes), a note for each figure that could not be drawn."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    files, notes = [], []
    shown = ("pair", "pbrs-ppo", "rnd-ppo")
    # Fig. 2: convergence curves per task, one panel per base algorithm with its variants
    for task in sorted({t for t, _ in groups}):
        bases = sorted({c["base"] for c in comps if c["task"] == task and c["kind"] in shown})
        if not bases:
            continue
        fig, axes = plt.subplots(1, len(bases), figsize=(5.2 * len(bases), 3.8), squeeze=False)
        for ax, base in zip(axes[0], bases):
            methods = [base] + [c["method"] for c in comps if c["task"] == task and c["base"] == base
                                and c["kind"] in shown]
            for m in methods:
                grid, values = ep.seed_matrix(groups[(task, m)])
                mean, lo, hi = _mean_band(values, n_boot)
                line, = ax.plot(grid, mean, label=f"{m} (n={values.shape[0]})")
                ax.fill_between(grid, lo, hi, alpha=0.25, color=line.get_color())
            thr = thresholds[(task, base)]
            ax.axhline(thr.value, color="grey", ls="--", lw=0.8, label=f"{THRESHOLD_LABEL} = {thr.value:.3g}")
            title = f"{task}"
            for c in comps:
                if c["task"] == task and c["base"] == base and c["kind"] == "pair":
                    title = (f"{task}: {c['pair']}  Δsteps {_pct_text(c['d_steps_pct'], c['holm_p_steps'])}, "
                             f"Δfinal {_pct_text(c['d_final_pct'], c['holm_p_final'])}"
                             + (f" (abs {c['d_final_abs']:+.3g})" if not math.isfinite(c["d_final_pct"]) else ""))
            ax.set_title(title, fontsize=8)
            ax.set_xlabel("agent steps")
            ax.set_ylabel("evaluation return (native)")
            handles, _ = ax.get_legend_handles_labels()
            handles.append(Patch(facecolor="grey", alpha=0.25, label=BAND_LABEL))
            ax.legend(handles=handles, fontsize=6)
        fig.suptitle("Fig. 2: mean over seeds; stars: Holm-adjusted p < 0.05 / 0.01 / 0.001 in the pair's family",
                     fontsize=8)
        path = out / f"fig2_curves_{task.replace('/', '_')}.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))

    # Fig. 4: per-task median steps-to-80% reduction with bootstrap CIs and Holm stars
    pairs = [c for c in comps if c["kind"] == "pair"]
    if pairs:
        fig, ax = plt.subplots(figsize=(6.8, 0.45 * len(pairs) + 1.3))
        labels = [f"{c['task']}  {c['pair']}" + ("  [primary]" if c["primary"] else "") for c in pairs]
        y = np.arange(len(pairs))
        val = np.array([c["d_steps_pct"] for c in pairs], dtype=float)
        lo = np.array([c["d_steps_lo"] for c in pairs], dtype=float)
        hi = np.array([c["d_steps_hi"] for c in pairs], dtype=float)
        ok = np.isfinite(val)
        err_ok = ok & np.isfinite(lo) & np.isfinite(hi)
        ax.barh(y[ok], val[ok], color="tab:blue", alpha=0.8)
        if err_ok.any():
            ax.errorbar(val[err_ok], y[err_ok], xerr=np.abs(np.vstack([val[err_ok] - lo[err_ok], hi[err_ok] - val[err_ok]])),
                        fmt="none", ecolor="black", capsize=3, lw=0.8)
        for yi, c, v, h in zip(y, pairs, val, hi):
            if not math.isfinite(v):
                ax.text(0, yi, " n/a", va="center", fontsize=8, color="dimgrey")
                continue
            s = st.stars(c["holm_p_steps"])
            if s:
                ax.text(np.nanmax([v, h, 0.0]), yi, " " + s, va="center", fontsize=10)
        ax.axvline(0, color="black", lw=0.8)
        ax.set_yticks(y, labels, fontsize=8)
        ax.set_xlabel("median reduction in steps to 80% (%)  [positive: H-variant faster]")
        fams = sorted({f"{c['family']} (m = {c['holm_m']})" for c in pairs})
        ax.set_title("Fig. 4: steps-to-80% reduction (threshold s0 + 80% of the gain), 95% bootstrap CI;\n"
                     f"* Holm-adjusted p < 0.05 within {', '.join(fams)}", fontsize=8)
        path = out / "fig4_steps_reduction.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))

    # Fig. 3: final score vs beta0 and vs lambda (ablation runs tagged beta<v> / lam<v>)
    abl = [c for c in comps if c["kind"] == "ablation" and ablation_axis(c["method"].partition("+")[2])]
    if not abl:
        notes.append("Fig. 3 not drawn: no ablation runs tagged beta<v> or lam<v> (--ablation beta-grid / lambda-grid)")
    for task, h in sorted({(c["task"], c["method"].partition("+")[0]) for c in abl}):
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        for ax, axis in zip(axes, ("beta0", "lam")):
            pts = []
            for c in abl:
                a = ablation_axis(c["method"].partition("+")[2])
                if c["task"] == task and c["method"].startswith(h + "+") and a and a[0] == axis:
                    finals = [r.returns[-ep.FINAL_EVALS:].mean() for r in groups[(task, c["method"])]]
                    lo_, hi_ = st.mean_ci(finals) if len(finals) > 1 else (np.nan, np.nan)
                    pts.append((a[1], float(np.mean(finals)), lo_, hi_, st.stars(c["holm_p_final"])))
            if not pts:
                ax.set_visible(False)
                continue
            pts.sort()
            x, m, lo_, hi_, s = zip(*pts)
            ax.errorbar(x, m, yerr=np.abs(np.nan_to_num(np.vstack([np.subtract(m, lo_), np.subtract(hi_, m)]))),
                        marker="o", capsize=3, label=f"{h} (bars: 95% bootstrap CI of the mean over seeds)")
            for xi, mi, si in zip(x, m, s):
                if si:
                    ax.annotate(si, (xi, mi), textcoords="offset points", xytext=(4, 4))
            base = parent_of(h)
            if (task, base) in groups:
                fb = [r.returns[-ep.FINAL_EVALS:].mean() for r in groups[(task, base)]]
                ax.axhline(np.mean(fb), color="grey", ls="--", label=f"{base} (base)")
            ax.set_xlabel("beta0" if axis == "beta0" else "lambda")
            ax.set_ylabel("final score (mean of last 5 evals)")
            ax.legend(fontsize=7)
        fig.suptitle(f"Fig. 3 {task}: ablations, mean with 95% CI; * Holm-adjusted p < 0.05 vs base "
                     "(ablation family)", fontsize=9)
        path = out / f"fig3_ablation_{task.replace('/', '_')}_{h}.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))

    # Figs. 5 and 6: IQM sample-efficiency curves and performance profiles (rliable's method)
    if aggregates and "taus" in aggregates:
        colours = {"base": "tab:grey", "h": "tab:blue"}
        names = {"base": "base algorithms", "h": "H-variants"}
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        frac = np.linspace(0, 100, CURVE_POINTS)
        for side in ("base", "h"):
            v, lo, hi = aggregates[side]["curve"]
            ax.plot(frac, v, color=colours[side], label=names[side])
            ax.fill_between(frac, lo, hi, color=colours[side], alpha=0.25)
        ax.axhline(1.0, color="black", ls=":", lw=0.8, label="baseline plateau")
        ax.set_xlabel("share of the budget (%)")
        ax.set_ylabel("IQM of normalised return")
        handles, _ = ax.get_legend_handles_labels()
        handles.append(Patch(facecolor="grey", alpha=0.25, label="band: 95% stratified bootstrap CI"))
        ax.legend(handles=handles, fontsize=7)
        ax.set_title("Fig. 5: IQM sample-efficiency curves, (return - s0)/(plateau - s0) of each pair's baseline",
                     fontsize=8)
        path = out / "fig5_iqm_curves.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        for side in ("base", "h"):
            v, lo, hi = aggregates[side]["profile"]
            ax.plot(aggregates["taus"], v, color=colours[side], label=names[side])
            ax.fill_between(aggregates["taus"], lo, hi, color=colours[side], alpha=0.25)
        ax.set_xlabel("normalised final score tau (1 = the baseline's plateau)")
        ax.set_ylabel("fraction of runs with score > tau")
        handles, _ = ax.get_legend_handles_labels()
        handles.append(Patch(facecolor="grey", alpha=0.25, label="band: 95% stratified bootstrap CI"))
        ax.legend(handles=handles, fontsize=7)
        ax.set_title("Fig. 6: performance profiles (score distributions over all runs of all pairs)", fontsize=8)
        path = out / "fig6_performance_profiles.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))
    else:
        notes.append("Figs. 5 and 6 not drawn: no pair with a baseline that improved (nothing to normalise by)")
    audit_files = audit_figures(out, groups, plt)
    if not audit_files:
        notes.append("Fig. 1 not drawn: no H-variant run has an audit.jsonl with decision or reward records "
                     "(run.py writes one unless --no-audit)")
    files += audit_files
    return files, notes


def _read_audit(folder: Path) -> tuple[dict, list[dict]]:
    """(header, records) of a run's audit.jsonl (runkeeper/audit.py); ({}, []) when there is none."""
    path = Path(folder) / "audit.jsonl"
    header, records = {}, []
    if not path.exists():
        return header, records
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue                              # a line being written
        if rec.get("kind") == "header":
            header = rec
        else:
            records.append(rec)
    return header, records


def audit_figures(out: Path, groups, plt, bins: int = 5) -> list[str]:
    """Fig. 1a: mean per-component log-odds contribution beta_t w_k h_hat_k(s, a) of the chosen
    action, by action (red: the prior raised that action's odds, blue: lowered them).
    Fig. 1b: mean per-predicate shaping increment lambda alpha_j (gamma psi_j(s') - psi_j(s)) over
    five phases of training; a white dot where the per-seed means differ from 0 (Wilcoxon signed-rank,
    p < 0.05, across seeds -- with 5 seeds the smallest two-sided p is 0.0625, so no dot can appear)."""
    files = []
    for (task, method), runs in sorted(groups.items()):
        if kind_of(method) != "pair":
            continue
        audits = [(r, *_read_audit(r.path)) for r in runs]
        audits = [(r, h, recs) for r, h, recs in audits if recs]
        if not audits:
            continue
        header = audits[0][1]
        comps = header.get("components") or ["sama", "dana", "bheda", "danda"]
        # sampled decisions only: an argmax decision (DQN's greedy branch) moves no probability
        dec = [rec for _, _, recs in audits for rec in recs if rec.get("kind") == "decision" and "log_odds" in rec]
        if dec:
            n_act = max(rec["action"] for rec in dec) + 1
            names = header.get("action_names") or []
            mat = np.full((n_act, len(comps) + 1), np.nan)
            for a in range(n_act):
                rs = [rec for rec in dec if rec["action"] == a]
                if rs:
                    mat[a, :-1] = [np.mean([rec["components"].get(c, 0.0) for rec in rs]) for c in comps]
                    mat[a, -1] = np.mean([rec["log_odds"] for rec in rs])
            lim = float(np.nanmax(np.abs(mat))) if np.isfinite(mat).any() else 1.0
            fig, ax = plt.subplots(figsize=(1.2 * (len(comps) + 1) + 2, 0.35 * n_act + 1.5))
            im = ax.imshow(mat, cmap="RdBu_r", vmin=-lim or -1, vmax=lim or 1, aspect="auto")
            ax.set_xticks(range(len(comps) + 1), list(comps) + ["total log-odds"], fontsize=8)
            ax.set_yticks(range(n_act), [names[a] if a < len(names) else str(a) for a in range(n_act)], fontsize=7)
            fig.colorbar(im, ax=ax, label="mean log-odds change of the chosen action")
            ax.set_title(f"Fig. 1a {task} {method}: HP contributions ({len(dec)} audited decisions, "
                         f"{len(audits)} seeds)", fontsize=8)
            path = out / f"fig1a_logodds_{task.replace('/', '_')}_{method}.png"
            _save_fig(fig, path)
            plt.close(fig)
            files.append(str(path))
        preds = header.get("predicates") or []
        rew = [(r.seed, rec) for r, _, recs in audits for rec in recs if rec.get("kind") == "reward"]
        if rew and preds:
            budget = max(r.budget for r, _, _ in audits) or 1
            seeds = sorted({s for s, _ in rew})
            cell = np.full((len(seeds), len(preds), bins), np.nan)      # per-seed mean increment
            for i, s in enumerate(seeds):
                for b in range(bins):
                    rs = [rec for ss, rec in rew if ss == s and min(bins - 1, int(bins * rec["step"] / budget)) == b]
                    if rs:
                        cell[i, :, b] = [np.mean([rec["increments"].get(p, 0.0) for rec in rs]) for p in preds]
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mean = np.nanmean(cell, axis=0)
            lim = float(np.nanmax(np.abs(mean))) if np.isfinite(mean).any() else 1.0
            fig, ax = plt.subplots(figsize=(6, 0.45 * len(preds) + 1.5))
            im = ax.imshow(mean, cmap="RdBu_r", vmin=-lim or -1, vmax=lim or 1, aspect="auto")
            for j in range(len(preds)):
                for b in range(bins):
                    v = cell[:, j, b]
                    v = v[np.isfinite(v)]
                    if len(v) >= 2 and st.wilcoxon_p(np.zeros(len(v)), v) < 0.05:
                        ax.plot(b, j, "o", color="white", markeredgecolor="black", ms=6)
            ax.set_yticks(range(len(preds)), preds, fontsize=8)
            ax.set_xticks(range(bins), [f"{100 * b // bins}-{100 * (b + 1) // bins}%" for b in range(bins)], fontsize=7)
            ax.set_xlabel("phase of training (share of the budget)")
            fig.colorbar(im, ax=ax, label="mean shaping increment (ΔPhi term)")
            ax.set_title(f"Fig. 1b {task} {method}: predicate contributions; o: Wilcoxon p < 0.05 over "
                         f"{len(seeds)} seeds", fontsize=8)
            path = out / f"fig1b_phi_{task.replace('/', '_')}_{method}.png"
            _save_fig(fig, path)
            plt.close(fig)
            files.append(str(path))
    return files


def main(runs_dir: str, out_dir: str | None = None, family: str = "paper", n_boot: int = st.N_BOOT) -> int:
    res = build(runs_dir, out_dir, n_boot=n_boot, family=family)
    print(f"report: {len(res['files'])} files in {res['out']} (start with report.md)")
    for line in res["left_out"]:
        print(f"  left out: {line}")
    for line in res["notes"]:
        print(f"  warning: {line}")
    return 0


def cli(argv: Sequence[str] | None = None) -> int:
    """``python -m protocol.report RUNS [--out DIR] [--family paper|full] [--n-boot N]``."""
    p = argparse.ArgumentParser(prog="python -m protocol.report", description="the report of a folder of runs")
    p.add_argument("runs", help="the --out folder of a grid (<task>/<algo>[+<tag>]/seed<k>/ below it)")
    p.add_argument("--out", default=None, help="where to write the tables and figures (default RUNS/report)")
    p.add_argument("--family", default="paper", help="Holm family of the pairs: paper (each task's primary pair x 3 "
                   "endpoints, Sec. VI) or full (every pair x 3 endpoints)")
    p.add_argument("--n-boot", type=int, default=st.N_BOOT, help="bootstrap resamples (default 10000)")
    ns = p.parse_args(argv)
    try:
        return main(ns.runs, ns.out, ns.family, ns.n_boot)
    except UsageError as exc:
        print(f"protocol.report: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
