"""Who is compared with whom, and every statistic of one comparison (Sec. VI): the pairs and the
secondary comparisons found from the run folders, ``compare`` (one row of comparisons.csv), each
task's primary pair, the Holm families and their adjustment.  protocol/report.py says what the
report makes of them; the sign convention of the Δ% is in its docstring.
"""
from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np

from hp_hr.variants import SECONDARY, base_of
from protocol import endpoints as ep
from protocol import stats as st

# Sec. VI names one primary pair per domain: DQN's on Atari, A2C's on the grid tasks, PPO's on
# Procgen's pixels, SAC's on continuous control
PRIMARY_BASE = {"atari": "dqn", "grid": "a2c", "procgen": "ppo", "box2d": "sac"}
BASE_ORDER = ("dqn", "a2c", "ppo", "sac")
# registry names that are one task of the paper (predicates/box2d.py: Table 3c's SAC pair on LunarLander)
PAPER_TASK = {"LunarLanderContinuous-v2": "LunarLander-v2"}
SCALE_FRACTION = 0.1       # |base final mean| below this share of the task's return range: no relative change
SIGNIFICANCE = 0.05
MIN_SEEDS = 5              # fewer seeds per method: a warning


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


def compare_all(groups: dict, by_group: dict, thresholds: dict, n_boot: int) -> tuple[list[dict], list[str], list[str]]:
    """One ``compare`` for each H-variant, secondary baseline, ablation and stress run against its
    base on the same task: (comparisons, warnings, what was left out and why)."""
    notes: list[str] = []
    left_out: list[str] = []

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
    return comps, notes, left_out
