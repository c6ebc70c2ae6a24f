"""The report: from a folder of run folders to the paper's tables and figures (Sec. V-D, VI, VII).

    python run.py --report runs [--report-out report]

Per run (``per_run.csv``): steps to 80% of the baseline's threshold, final score, budget used,
wall-clock.  Per task and comparison (``comparisons.csv``, every number): median ± IQR and
mean ± SE of each endpoint, Hedges' g with a 10,000-sample bootstrap 95% CI, Welch's t-test,
Wilcoxon signed-rank paired by seed, stability with a permutation test, Holm-adjusted p-values.
Tables (CSV and Markdown): Table 2 (aggregate), Table 3 (domains), Tables 3a-3e (per task and pair),
the secondary baselines, the ablations, the robustness stress test, the robust aggregates (IQM,
probability of improvement) and the overhead table (Sec. IV-H).  Figures (PNG): convergence curves
(Fig. 2), ablations vs beta0 / lambda (Fig. 3), per-task steps-to-80% reduction (Fig. 4), and from
the runs' audit logs (audit.jsonl) the log-odds contributions by component (Fig. 1a) and the
predicate shaping contributions (Fig. 1b).

Comparisons and families (Sec. VI):
* primary: each H-variant ``h-X`` against its parent ``X`` on the same task, 3 endpoints each; one
  Holm–Bonferroni family over all tasks x pairs x endpoints;
* secondary families, each with its own Holm correction: ``pbrs-ppo`` vs ``ppo``, ``rnd-ppo`` vs
  ``ppo``, the ablations (``h-X+<tag>`` vs ``X``), and the stress test (``h-X+corrupt25`` vs the
  clean ``h-X``, reported as Delta_robust).
The p-value adjusted in the tables is Welch's for steps and final score and the permutation test's
for stability; Wilcoxon p-values are reported beside them and Holm-adjusted in the same families.

Sign convention of the percentage changes: positive means the H-variant is better.
    Δsteps% = (median_base - median_H) / median_base * 100      (fewer steps is better)
    Δfinal% = (mean_H - mean_base) / |mean_base| * 100          (higher return is better)
    Δstab%  = (stab_base - stab_H) / stab_base * 100            (lower std/|mean| is better)
    Delta_robust = (metric_corrupt - metric_clean) / |metric_clean| * 100   (Sec. VIII-A, raw sign)
Every file is written to a temporary name and renamed into place (no half-written file).
"""
from __future__ import annotations

import csv
import io
import json
import math
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from protocol import endpoints as ep
from protocol import stats as st
from runkeeper.cli import UsageError
from runkeeper.files import atomic_write

DOMAIN_TABLES = (("atari", "3a", "Atari-RAM"), ("grid", "3b", "Grid/Planning"), ("box2d", "3c", "Continuous"),
                 ("procgen", "3d", "Procgen"))
OTHER_TABLE = ("3e", "Other tasks (not in the paper)")
ENDPOINTS = ("steps_to_80", "final_score", "stability")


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
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110, bbox_inches="tight"))


# --------------------------------------------------------------------------------------------
# Who is compared with whom
# --------------------------------------------------------------------------------------------

def parent_of(method: str) -> str:
    """The baseline whose threshold a method is measured against: h-X and h-X+tag -> X,
    pbrs-ppo / rnd-ppo -> ppo, a base algorithm -> itself."""
    algo = method.partition("+")[0]
    if algo.startswith("h-"):
        return algo[2:]
    if algo in ("pbrs-ppo", "rnd-ppo"):
        return "ppo"
    return algo


def family_of(method: str) -> str | None:
    algo, _, tag = method.partition("+")
    if tag.startswith("corrupt"):
        return "stress"
    if tag:
        return "ablation"
    if algo.startswith("h-"):
        return "primary"
    if algo in ("pbrs-ppo", "rnd-ppo"):
        return algo
    return None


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


def _iqr(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.subtract(*np.percentile(x, [75, 25]))) if len(x) else float("nan")


def _se(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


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


def compare(task: str, domain: str, base: str, method: str, family: str, rows_b: list[dict], rows_h: list[dict],
            n_boot: int = st.N_BOOT) -> dict:
    """Every statistic of one comparison (one row of comparisons.csv)."""
    by_b = {r["seed"]: r for r in rows_b}
    by_h = {r["seed"]: r for r in rows_h}
    common = sorted(set(by_b) & set(by_h))
    out: dict[str, Any] = {"task": task, "domain": domain, "family": family, "base": base, "method": method,
                           "pair": f"{base.upper()}→{method.upper()}", "n_base": len(rows_b), "n_h": len(rows_h),
                           "n_paired": len(common)}
    notes = []
    if set(by_b) != set(by_h):
        notes.append(f"seeds differ (base {sorted(by_b)}, {method} {sorted(by_h)}): Welch/bootstrap use all, "
                     f"Wilcoxon the {len(common)} common seeds")
    for key, lower in (("steps_to_80", True), ("final_score", False)):
        b = np.array([r[key] for r in rows_b], dtype=float)
        h = np.array([r[key] for r in rows_h], dtype=float)
        pb = np.array([by_b[s][key] for s in common], dtype=float)
        ph = np.array([by_h[s][key] for s in common], dtype=float)
        short = "steps" if key == "steps_to_80" else "final"
        out.update({f"base_{short}_median": float(np.median(b)), f"h_{short}_median": float(np.median(h)),
                    f"base_{short}_iqr": _iqr(b), f"h_{short}_iqr": _iqr(h),
                    f"base_{short}_mean": float(np.mean(b)), f"h_{short}_mean": float(np.mean(h)),
                    f"base_{short}_se": _se(b), f"h_{short}_se": _se(h),
                    f"g_{short}": st.hedges_g(b, h)})
        out[f"g_{short}_lo"], out[f"g_{short}_hi"] = st.hedges_g_ci(b, h, n_resamples=n_boot)
        out[f"p_welch_{short}"] = st.welch_p(b, h)
        out[f"p_wilcoxon_{short}"] = st.wilcoxon_p(pb, ph)
        out[f"paired_diff_{short}_lo"], out[f"paired_diff_{short}_hi"] = st.bootstrap_ci(
            np.mean, ph - pb, n_resamples=n_boot) if len(common) > 1 else (float("nan"), float("nan"))
        if key == "steps_to_80":
            out["d_steps_pct"] = pct_change(float(np.median(b)), float(np.median(h)), lower_is_better=True)
            out["d_steps_lo"], out["d_steps_hi"] = st.bootstrap_ci(_steps_reduction, b, h, n_resamples=n_boot)
            out["p_improve_steps"] = st.probability_of_improvement(b, h, higher_is_better=False)
        else:
            out["d_final_pct"] = pct_change(float(np.mean(b)), float(np.mean(h)), lower_is_better=False)
            out["d_final_lo"], out["d_final_hi"] = st.bootstrap_ci(_final_change, b, h, n_resamples=n_boot)
            out["p_improve_final"] = st.probability_of_improvement(b, h, higher_is_better=True)
    fb = [r["final_score"] for r in rows_b]
    fh = [r["final_score"] for r in rows_h]
    out["base_stab"], out["h_stab"] = ep.stability(fb), ep.stability(fh)
    out["d_stab_pct"] = pct_change(out["base_stab"], out["h_stab"], lower_is_better=True)
    out["d_stab_lo"], out["d_stab_hi"] = st.bootstrap_ci(_stab_reduction, fb, fh, n_resamples=n_boot)
    out["p_perm_stab"] = st.stability_p(fb, fh, n_resamples=n_boot)
    out["notes"] = "; ".join(notes)
    return out


def adjust(comparisons: list[dict]) -> None:
    """Holm–Bonferroni within each family, over its comparisons x 3 endpoints (in place)."""
    fams = defaultdict(list)
    for c in comparisons:
        fams[c["family"]].append(c)
    for fam in fams.values():
        for test, cols in (("welch", ("p_welch_steps", "p_welch_final", "p_perm_stab")),
                           ("wilcoxon", ("p_wilcoxon_steps", "p_wilcoxon_final", "p_perm_stab"))):
            ps = [c[col] for c in fam for col in cols]
            adj = st.holm(ps)
            for i, c in enumerate(fam):
                for k, col in enumerate(cols):
                    name = {"p_welch_steps": "adj_p_steps", "p_welch_final": "adj_p_final", "p_perm_stab": "adj_p_stab",
                            "p_wilcoxon_steps": "adj_p_wilcoxon_steps", "p_wilcoxon_final": "adj_p_wilcoxon_final"}[col]
                    if test == "wilcoxon" and col == "p_perm_stab":
                        continue
                    c[name] = float(adj[3 * i + k])


# --------------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------------

TABLE3_COLS = ["task", "pair", "base_steps_median", "h_steps_median", "d_steps_pct", "base_final_mean",
               "h_final_mean", "d_final_pct", "base_stab", "h_stab", "d_stab_pct", "adj_p_steps", "adj_p_final",
               "adj_p_stab"]
TABLE3_HEAD = ["Task", "Pair", "Base steps80 med", "H steps80 med", "ΔSteps80 %", "Base final mean",
               "H final mean", "ΔFinal %", "Base stab", "H stab", "ΔStab %", "Adj p steps", "Adj p final",
               "Adj p stab"]
DETAIL_COLS = ["family", "task", "domain", "base", "method", "n_base", "n_h", "n_paired",
               "base_steps_median", "base_steps_iqr", "h_steps_median", "h_steps_iqr", "base_steps_mean", "base_steps_se",
               "h_steps_mean", "h_steps_se", "d_steps_pct", "d_steps_lo", "d_steps_hi", "g_steps", "g_steps_lo",
               "g_steps_hi", "p_welch_steps", "p_wilcoxon_steps", "adj_p_steps", "adj_p_wilcoxon_steps",
               "paired_diff_steps_lo", "paired_diff_steps_hi", "p_improve_steps",
               "base_final_median", "base_final_iqr", "h_final_median", "h_final_iqr", "base_final_mean", "base_final_se",
               "h_final_mean", "h_final_se", "d_final_pct", "d_final_lo", "d_final_hi", "g_final", "g_final_lo",
               "g_final_hi", "p_welch_final", "p_wilcoxon_final", "adj_p_final", "adj_p_wilcoxon_final",
               "paired_diff_final_lo", "paired_diff_final_hi", "p_improve_final",
               "base_stab", "h_stab", "d_stab_pct", "d_stab_lo", "d_stab_hi", "p_perm_stab", "adj_p_stab", "notes"]
PER_RUN_COLS = ["task", "domain", "method", "algo", "tag", "seed", "steps_to_80", "crossed", "threshold",
                "final_score", "budget", "budget_used", "early_stopped", "evaluations", "wall_s", "gpu_hours",
                "status", "path"]


def _table3_rows(comps: Iterable[dict]) -> list[dict]:
    rows = []
    for c in comps:
        r = {h: c.get(k, "") for k, h in zip(TABLE3_COLS, TABLE3_HEAD)}
        for k in ("Base steps80 med", "H steps80 med"):
            r[k] = r[k] / 1000 if isinstance(r[k], float) else r[k]     # k steps, as in the paper's tables
        rows.append(r)
    return rows


def _pct_digits(cols: Sequence[str]) -> dict[str, int]:
    return {c: (3 if c.startswith(("Adj p", "Base stab", "H stab")) else 2 if "final" in c else 1) for c in cols}


def build(runs_dir: str | Path, out_dir: str | Path | None = None, n_boot: int = st.N_BOOT,
          figures: bool = True) -> dict:
    """Write every table and figure; return {"out": folder, "files": [...], "left_out": [...]}."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        raise UsageError(f"--report: no such folder {str(runs_dir)!r}; give the --out folder of a grid")
    out = Path(out_dir) if out_dir else runs_dir / "report"
    runs, left_out = ep.discover(runs_dir)
    if not runs:
        raise UsageError(f"--report: no finished run (a <task>/<algo>/seed<k>/summary.json) under {str(runs_dir)!r}"
                         + (f"; {len(left_out)} unfinished folder(s), e.g. {left_out[0]}" if left_out else ""))
    groups: dict[tuple[str, str], list[ep.RunRecord]] = defaultdict(list)
    for r in runs:
        groups[(r.task, r.method)].append(r)
    for k in groups:
        groups[k].sort(key=lambda r: r.seed)

    # ---- thresholds from each task's baselines, then the per-run endpoints -------------------
    thresholds: dict[tuple[str, str], ep.Threshold] = {}
    notes: list[str] = []
    for (task, method), rs in groups.items():
        if parent_of(method) == method:
            thresholds[(task, method)] = ep.baseline_threshold(rs)
            if thresholds[(task, method)].degenerate:
                notes.append(f"{task}: the baseline {method} never improved on its first evaluation "
                             f"(plateau {thresholds[(task, method)].plateau:.3g} <= s0 "
                             f"{thresholds[(task, method)].s0:.3g}); steps to 80% are not informative")
    per_run, by_group = [], defaultdict(list)
    for (task, method), rs in sorted(groups.items()):
        thr = thresholds.get((task, parent_of(method)))
        if thr is None:
            left_out.append(f"{task}/{method}: no run of its baseline {parent_of(method)} on {task}; steps to 80% "
                            "left out and no comparison made")
        for r in rs:
            row = ep.run_endpoints(r, thr)
            dev = str(r.config.get("args", {}).get("device", "cpu"))
            row["gpu_hours"] = row["wall_s"] / 3600 if dev.startswith("cuda") else float("nan")
            per_run.append(row)
            by_group[(task, method)].append(row)
    files = []

    def save_table(name: str, rows: list[dict], cols: Sequence[str], title: str, md_cols=None, digits=None) -> str:
        write_csv(out / f"{name}.csv", rows, cols)
        files.append(str(out / f"{name}.csv"))
        md = f"### {title}\n\n" + (markdown(rows, md_cols or cols, digits) if rows else "_no rows_\n")
        write_text(out / f"{name}.md", md)
        files.append(str(out / f"{name}.md"))
        return md

    save_table("per_run", per_run, PER_RUN_COLS, "Per run")

    # ---- comparisons -----------------------------------------------------------------------
    comps = []
    for (task, method), rows in sorted(by_group.items()):
        fam = family_of(method)
        if fam is None:
            continue
        base = method.partition("+")[0] if fam == "stress" else parent_of(method)
        if (task, base) not in by_group or (task, parent_of(method)) not in thresholds:
            if fam == "stress":
                left_out.append(f"{task}/{method}: no clean {base} runs; Delta_robust left out")
            continue
        domain = rows[0]["domain"]
        comps.append(compare(task, domain, base, method, fam, by_group[(task, base)], rows, n_boot))
    adjust(comps)
    write_csv(out / "comparisons.csv", comps, DETAIL_COLS)
    files.append(str(out / "comparisons.csv"))

    primary = [c for c in comps if c["family"] == "primary"]
    md_parts = ["# Report\n", f"Runs folder: `{runs_dir}`; {len(runs)} finished runs, {len(groups)} (task, method) "
                f"groups; bootstrap resamples: {n_boot}.\n",
                "Sign convention: a positive Δ% means the H-variant is better (fewer steps, higher final "
                "score, lower std/|mean|). Adjusted p: Holm–Bonferroni within each family over "
                "comparisons x 3 endpoints (Welch for steps/final, permutation test for stability). "
                "Steps in thousands of agent steps.\n"]

    # ---- Table 2: aggregate ----------------------------------------------------------------
    t2 = []
    for key, name in (("d_steps_pct", "Steps to 80% reduction (median)"), ("d_final_pct", "Final score improvement (median)"),
                      ("d_stab_pct", "Stability reduction (median)")):
        vals = np.array([c[key] for c in primary], dtype=float)
        vals = vals[np.isfinite(vals)]
        lo, hi = st.median_ci(vals) if len(vals) > 1 else (float("nan"), float("nan"))
        adj = {"d_steps_pct": "adj_p_steps", "d_final_pct": "adj_p_final", "d_stab_pct": "adj_p_stab"}[key]
        sig = sum(1 for c in primary if c.get(adj, 1.0) < 0.05 and c[key] > 0)
        t2.append({"Metric": name, "Value": float(np.median(vals)) if len(vals) else float("nan"),
                   "95% CI lower": lo, "95% CI upper": hi, "Unit": "%", "Pairs": len(vals),
                   "Significant improvements (adj p < 0.05)": f"{sig}/{len(primary)}"})
    md_parts.append(save_table("table2_aggregate", t2, list(t2[0]), "Table 2 — Aggregate over tasks x pairs "
                               "(median of the per-pair Δ%, bootstrap 95% CI)"))

    # ---- Table 3: domains; Tables 3a-3e: per task and pair -----------------------------------
    t3 = []
    for dom in sorted({c["domain"] for c in primary}):
        cs = [c for c in primary if c["domain"] == dom]
        t3.append({"Domain": dict((d, n) for d, _, n in DOMAIN_TABLES).get(dom, dom),
                   "Tasks": len({c["task"] for c in cs}), "Pairs": len(cs),
                   **{lab: float(np.nanmedian([c[k] for c in cs])) if any(math.isfinite(c[k]) for c in cs) else float("nan")
                      for k, lab in (("d_steps_pct", "Steps Δ%"), ("d_final_pct", "Final Δ%"), ("d_stab_pct", "Stability Δ%"))}})
    if t3:
        md_parts.append(save_table("table3_domains", t3, list(t3[0]), "Table 3 — Domain summary (medians)"))
    known = {d for d, _, _ in DOMAIN_TABLES}
    for dom, num, title in DOMAIN_TABLES + ((None,) + OTHER_TABLE,):
        cs = [c for c in primary if (c["domain"] == dom if dom else c["domain"] not in known)]
        if cs:
            md_parts.append(save_table(f"table{num}", _table3_rows(cs), TABLE3_HEAD, f"Table {num} — {title}",
                                       digits=_pct_digits(TABLE3_HEAD)))
    for fam, title in (("pbrs-ppo", "Secondary: PBRS-PPO vs PPO"), ("rnd-ppo", "Secondary: RND-PPO vs PPO"),
                       ("ablation", "Ablations (each variant vs the base algorithm)")):
        cs = [c for c in comps if c["family"] == fam]
        if cs:
            rows = _table3_rows(cs)
            for r, c in zip(rows, cs):
                r["Pair"] = f"{c['base']}→{c['method']}"
            md_parts.append(save_table(f"table_{fam.replace('-', '_')}", rows, TABLE3_HEAD, title,
                                       digits=_pct_digits(TABLE3_HEAD)))

    # ---- the stress test (Sec. VIII-A) -----------------------------------------------------
    stress = [c for c in comps if c["family"] == "stress"]
    if stress:
        rows = [{"Task": c["task"], "Clean": c["base"], "Corrupt": c["method"],
                 "Clean steps80 med (k)": c["base_steps_median"] / 1000, "Corrupt steps80 med (k)": c["h_steps_median"] / 1000,
                 "Δrobust steps %": pct_change(c["base_steps_median"], c["h_steps_median"], lower_is_better=False),
                 "Clean final mean": c["base_final_mean"], "Corrupt final mean": c["h_final_mean"],
                 "Δrobust final %": pct_change(c["base_final_mean"], c["h_final_mean"], lower_is_better=False),
                 "Adj p steps": c["adj_p_steps"], "Adj p final": c["adj_p_final"]} for c in stress]
        md_parts.append(save_table("table_robustness", rows, list(rows[0]),
                                   "Robustness (Sec. VIII-A): Δrobust = (corrupt - clean)/|clean| x 100%; "
                                   "for steps a positive value means slower", digits={"Adj p steps": 3, "Adj p final": 3}))

    # ---- robust aggregates: IQM (stratified bootstrap), probability of improvement -----------
    if primary:
        rows = []
        norm = {"base": defaultdict(list), "h": defaultdict(list)}
        for c in primary:
            thr = thresholds[(c["task"], c["base"])]
            span = thr.plateau - thr.s0
            if span <= 0:
                continue
            for side, m in (("base", c["base"]), ("h", c["method"])):
                norm[side][(c["task"], c["base"])] += [(r["final_score"] - thr.s0) / span for r in by_group[(c["task"], m)]]
        for side, label in (("base", "base algorithms"), ("h", "H-variants")):
            v, lo, hi = st.stratified_bootstrap_iqm(norm[side], n_resamples=n_boot)
            rows.append({"Statistic": f"IQM of normalised final score, {label}", "Value": v, "95% CI lower": lo,
                         "95% CI upper": hi})
        for key, label in (("p_improve_steps", "P(H needs fewer steps to 80%)"), ("p_improve_final", "P(H final > base final)")):
            vals = [c[key] for c in primary if math.isfinite(c[key])]
            lo, hi = st.mean_ci(vals) if len(vals) > 1 else (float("nan"), float("nan"))
            rows.append({"Statistic": f"{label}, mean over pairs", "Value": float(np.mean(vals)) if vals else float("nan"),
                         "95% CI lower": lo, "95% CI upper": hi})
        md_parts.append(save_table("robust_aggregates", rows, list(rows[0]),
                                   "Robust aggregates: IQM (normalised: (score - s0)/(plateau - s0) of the baseline; "
                                   "CI by bootstrap stratified by task) and probability of improvement",
                                   digits={"Value": 3, "95% CI lower": 3, "95% CI upper": 3}))

    # ---- overhead (Sec. IV-H) --------------------------------------------------------------
    ov = []
    wall = {k: np.array([r["wall_s"] for r in v], dtype=float) for k, v in by_group.items()}
    for (task, method), w in sorted(wall.items()):
        base = parent_of(method)
        wb = wall.get((task, base))
        gh = [r["gpu_hours"] for r in by_group[(task, method)] if math.isfinite(r["gpu_hours"])]
        ov.append({"Task": task, "Method": method, "Runs": len(w), "Wall s mean": float(np.mean(w)),
                   "Wall s sd": float(np.std(w, ddof=1)) if len(w) > 1 else float("nan"),
                   "Overhead vs base %": (float(np.mean(w)) - float(np.mean(wb))) / float(np.mean(wb)) * 100
                   if wb is not None and method != base and np.mean(wb) > 0 else float("nan"),
                   "GPU-hours mean": float(np.mean(gh)) if gh else float("nan")})
    gpu_note = ("GPU-hours: wall-clock of runs with --device cuda (GPU-hours sampled by nvidia-smi are in the grid "
                "manifest)" if any(math.isfinite(r["gpu_hours"]) for r in per_run) else
                "no GPU: every run used the CPU, GPU-hours not applicable")
    md_parts.append(save_table("overhead", ov, list(ov[0]), f"Overhead (Sec. IV-H): wall-clock from first reset to "
                               f"final update, mean ± sd over seeds; {gpu_note}"))

    # ---- figures ---------------------------------------------------------------------------
    if figures:
        figs = make_figures(out, groups, thresholds, comps, n_boot)
        files += figs
        md_parts.append("### Figures\n\n" + "\n".join(f"![{Path(f).stem}]({Path(f).name})" for f in figs) + "\n")
    if notes or left_out:
        md_parts.append("### Left out and warnings\n\n" + "\n".join(f"- {n}" for n in notes + left_out) + "\n")
    write_text(out / "report.md", "\n".join(md_parts))
    files.append(str(out / "report.md"))
    return {"out": str(out), "files": files, "left_out": left_out, "notes": notes, "comparisons": comps}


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


def make_figures(out: Path, groups, thresholds, comps: list[dict], n_boot: int) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    # Fig. 2: convergence curves per task, one panel per base algorithm with its variants
    for task in sorted({t for t, _ in groups}):
        bases = sorted({c["base"] for c in comps if c["task"] == task and c["family"] in ("primary", "pbrs-ppo", "rnd-ppo")})
        if not bases:
            continue
        fig, axes = plt.subplots(1, len(bases), figsize=(5.2 * len(bases), 3.6), squeeze=False)
        for ax, base in zip(axes[0], bases):
            methods = [base] + [c["method"] for c in comps if c["task"] == task and c["base"] == base
                                and c["family"] in ("primary", "pbrs-ppo", "rnd-ppo")]
            for m in methods:
                grid, values = ep.seed_matrix(groups[(task, m)])
                mean, lo, hi = _mean_band(values, n_boot)
                ax.plot(grid, mean, label=f"{m} (n={values.shape[0]})")
                ax.fill_between(grid, lo, hi, alpha=0.25)
            thr = thresholds[(task, base)]
            ax.axhline(thr.value, color="grey", ls="--", lw=0.8, label="80% threshold")
            for c in comps:
                if c["task"] == task and c["base"] == base and c["family"] == "primary":
                    ax.set_title(f"{task}: {c['pair']}  Δsteps {c['d_steps_pct']:.0f}%{st.stars(c['adj_p_steps'])}, "
                                 f"Δfinal {c['d_final_pct']:.0f}%{st.stars(c['adj_p_final'])}", fontsize=8)
            ax.set_xlabel("agent steps")
            ax.set_ylabel("evaluation return (native)")
            ax.legend(fontsize=7)
        path = out / f"fig2_curves_{task.replace('/', '_')}.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))

    # Fig. 4: per-task median steps-to-80% reduction with bootstrap CIs and Holm stars
    primary = [c for c in comps if c["family"] == "primary"]
    if primary:
        fig, ax = plt.subplots(figsize=(6.5, 0.45 * len(primary) + 1.2))
        labels = [f"{c['task']}  {c['pair']}" for c in primary]
        y = np.arange(len(primary))
        val = np.array([c["d_steps_pct"] for c in primary], dtype=float)
        lo = np.array([c["d_steps_lo"] for c in primary], dtype=float)
        hi = np.array([c["d_steps_hi"] for c in primary], dtype=float)
        err = np.vstack([np.nan_to_num(val - lo), np.nan_to_num(hi - val)])
        ax.barh(y, np.nan_to_num(val), xerr=np.abs(err), color="tab:blue", alpha=0.8, capsize=3)
        for yi, c, v, h in zip(y, primary, val, hi):
            s = st.stars(c["adj_p_steps"])
            if s:
                ax.text(np.nanmax([v, h, 0.0]), yi, " " + s, va="center", fontsize=10)
        ax.axvline(0, color="black", lw=0.8)
        ax.set_yticks(y, labels, fontsize=8)
        ax.set_xlabel("median reduction in steps to 80% (%)  [positive: H-variant faster]")
        ax.set_title("Steps-to-80% reduction, 95% bootstrap CI; * Holm-adjusted p < 0.05", fontsize=9)
        path = out / "fig4_steps_reduction.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))

    # Fig. 3: final score vs beta0 and vs lambda (ablation runs tagged beta<v> / lam<v>)
    abl = [c for c in comps if c["family"] == "ablation" and ablation_axis(c["method"].partition("+")[2])]
    for task, h in sorted({(c["task"], c["method"].partition("+")[0]) for c in abl}):
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        for ax, axis in zip(axes, ("beta0", "lam")):
            pts = []
            for c in abl:
                a = ablation_axis(c["method"].partition("+")[2])
                if c["task"] == task and c["method"].startswith(h + "+") and a and a[0] == axis:
                    finals = [r.returns[-ep.FINAL_EVALS:].mean() for r in groups[(task, c["method"])]]
                    lo_, hi_ = st.mean_ci(finals) if len(finals) > 1 else (np.nan, np.nan)
                    pts.append((a[1], float(np.mean(finals)), lo_, hi_, st.stars(c["adj_p_final"])))
            if not pts:
                ax.set_visible(False)
                continue
            pts.sort()
            x, m, lo_, hi_, s = zip(*pts)
            ax.errorbar(x, m, yerr=np.abs(np.vstack([np.subtract(m, lo_), np.subtract(hi_, m)])), marker="o", capsize=3,
                        label=h)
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
        fig.suptitle(f"{task}: ablations, mean with 95% CI; * Holm-adjusted p < 0.05 vs base", fontsize=9)
        path = out / f"fig3_ablation_{task.replace('/', '_')}_{h}.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(str(path))
    files += audit_figures(out, groups, plt)
    return files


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
        if family_of(method) != "primary":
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


def main(runs_dir: str, out_dir: str | None = None) -> int:
    res = build(runs_dir, out_dir)
    print(f"report: {len(res['files'])} files in {res['out']} (start with report.md)")
    for line in res["left_out"]:
        print(f"  left out: {line}")
    for line in res["notes"]:
        print(f"  warning: {line}")
    return 0
