"""The report's tables: the output helpers (every file atomic, Markdown beside each CSV), the
column lists, and one function per table or group of tables that ``protocol.report.build`` calls in
the order of report.md.  Each writes through a ``Writer``, which keeps the list of files and the
Markdown parts of report.md.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from protocol.aggregates import _normalised, profiles_and_curves, robust_rows, table2_intervals
from protocol.comparisons import (SIGNIFICANCE, _finite, _mean, family_caption, improved, parent_of, pct_change,
                                  wilcoxon_floor_note)
from runkeeper.files import atomic_write

DOMAIN_TABLES = (("atari", "3a", "Atari-RAM"), ("grid", "3b", "Grid/Planning"), ("box2d", "3c", "Continuous"),
                 ("procgen", "3d", "Procgen"))
OTHER_TABLE = ("3e", "Other tasks (not in the paper)")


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



class Writer:
    """The report's folder: each table as CSV and Markdown, the files in the order written (``files``)
    and the Markdown parts of report.md (``md``)."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.files: list[str] = []
        self.md: list[str] = []

    def csv(self, name: str, rows: Sequence[dict], columns: Sequence[str] | None = None) -> None:
        write_csv(self.out / f"{name}.csv", rows, columns)
        self.files.append(str(self.out / f"{name}.csv"))

    def text(self, filename: str, text: str) -> None:
        write_text(self.out / filename, text)
        self.files.append(str(self.out / filename))

    def table(self, name: str, rows: list[dict], cols: Sequence[str], title: str, md_cols=None, digits=None,
              in_report: bool = True) -> str:
        """``name``.csv and ``name``.md; the Markdown joins report.md unless ``in_report`` is False."""
        self.csv(name, rows, cols)
        md = f"### {title}\n\n" + (markdown(rows, md_cols or cols, digits) if rows else "_no rows_\n")
        self.text(f"{name}.md", md)
        if in_report:
            self.md.append(md)
        return md


# --------------------------------------------------------------------------------------------
# Columns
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
PER_RUN_COLS = ["task", "domain", "method", "algo", "tag", "seed", "steps_to_80", "crossed", "steps_first_eval",
                "threshold", "final_score", "budget", "budget_used", "early_stopped", "evaluations", "wall_s", "cpu_s",
                "gpu_hours", "cpu_kind", "status", "path"]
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


# --------------------------------------------------------------------------------------------
# The tables, in the order of report.md
# --------------------------------------------------------------------------------------------

def table2(w: Writer, pairs: list[dict], by_group: dict, fam_info: dict, n_boot: int) -> None:
    """Table 2: the medians over pairs of each endpoint's Δ%, their CIs and the tasks significant."""
    primary = [c for c in pairs if c["primary"]]
    tasks = sorted({c["paper_task"] for c in pairs})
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
    w.table(
        "table2_aggregate", t2, list(t2[0]),
        f"Table 2 — Aggregate over {len(pairs)} pairs on {len(tasks)} tasks (median of the per-pair Δ%; 95% CI from "
        f"{n_boot} bootstrap resamples of the runs within each task and method; Pairs: the pairs whose Δ% is defined). "
        f"Significance is counted per task: its primary pair improves with Holm-adjusted p < 0.05, Holm over m = "
        f"{m_primary} tests ({_families_text(fam_info, [n for n in ('primary', 'all pairs') if n in fam_info]) or 'no pairs'})")


def domain_tables(w: Writer, pairs: list[dict], fam_info: dict) -> None:
    """Table 3 (domains), Tables 3a-3e (per task and pair) and the pairs beside the paper's numbers."""
    pair_fams = [n for n in ("primary", "other pairs", "all pairs") if n in fam_info]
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
        w.table("table3_domains", t3, list(t3[0]), "Table 3 — Domain summary (medians over the "
                "pairs whose Δ% is defined; '... pairs' says how many)")
    known = {d for d, _, _ in DOMAIN_TABLES}
    cap3 = _families_text(fam_info, pair_fams)
    for dom, num, title in DOMAIN_TABLES + ((None,) + OTHER_TABLE,):
        cs = [c for c in pairs if (c["domain"] == dom if dom else c["domain"] not in known)]
        if cs:
            w.table(f"table{num}", _table3_rows(cs), TABLE3_HEAD, f"Table {num} — {title}; {cap3}",
                    digits=_pct_digits(TABLE3_HEAD))
    if pairs:
        w.table("table_vs_paper", vs_paper_rows(pairs), VS_PAPER_COLS,
                "Measured beside the paper — each pair's Δ% with its 95% CI (bootstrap over "
                f"the runs) and Holm-adjusted p ({cap3}), next to the paper's figure for the same "
                "pair (Tables 3a-3d), its larger task, or its domain median / aggregate "
                "(protocol/paper_numbers.py)", md_cols=VS_PAPER_MD)


def secondary_tables(w: Writer, comps: list[dict], fam_info: dict) -> None:
    """PBRS-PPO and RND-PPO against PPO, and each ablation against its base."""
    for kind, title in (("pbrs-ppo", "Secondary: PBRS-PPO vs PPO"), ("rnd-ppo", "Secondary: RND-PPO vs PPO"),
                        ("ablation", "Ablations (each variant vs the base algorithm)")):
        cs = [c for c in comps if c["kind"] == kind]
        if cs:
            rows = _table3_rows(cs)
            for r, c in zip(rows, cs):
                r["Pair"] = f"{c['base']}→{c['method']}"
            w.table(f"table_{kind.replace('-', '_')}", rows, TABLE3_HEAD,
                    f"{title}; {_families_text(fam_info, [kind])}", digits=_pct_digits(TABLE3_HEAD))


def tests_table(w: Writer, comps: list[dict], fam_info: dict) -> None:
    """Every test, family by family (where the Wilcoxon columns are printed)."""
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
    w.csv("table_tests", test_rows, TESTS_HEAD)
    tests_md = "### Tests and their Holm families (Welch and Wilcoxon side by side)\n\n" + "\n".join(test_md)
    w.text("table_tests.md", tests_md)
    w.md.append(tests_md)


def ablation_matrix(w: Writer, comps: list[dict], pairs: list[dict], groups: dict) -> None:
    """Per task and pair: none / HP only / HR only / HP+HR."""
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
        w.csv("table_ablation_matrix", abl_rows, ABLATION_HEAD)
        text = ("### Ablations per task and pair (Sec. IV-G): none = the base, HP only = h-X+hp-only (--lam 0), "
                "HR only = h-X+hr-only (--beta0 0) where run, else PBRS-PPO for a PPO pair, HP+HR = h-X; Δ against the "
                "base; each adjusted p from the family named beside it\n\n" + "\n".join(abl_md))
        w.text("table_ablation_matrix.md", text)
        w.md.append(text)


def robustness_table(w: Writer, comps: list[dict], fam_info: dict) -> None:
    """The stress test (Sec. VIII-A): the corrupted H-variant against the clean one."""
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
        w.table("table_robustness", rows, list(rows[0]),
                "Robustness (Sec. VIII-A): Δrobust = (corrupt - clean)/|clean| x 100%; "
                f"for steps a positive value means slower; {_families_text(fam_info, ['stress'])}",
                digits={"Holm p steps": 3, "Holm p final": 3})


def robust_tables(w: Writer, pairs: list[dict], thresholds: dict, by_group: dict, groups: dict,
                  n_boot: int) -> tuple[dict, list[str]]:
    """The robust aggregates (rliable's method), the performance profiles and the IQM curves:
    (the arrays Figs. 5 and 6 draw, a warning when nothing could be normalised)."""
    norm = _normalised(pairs, thresholds, by_group, groups)
    aggregates: dict[str, Any] = {}
    notes = []
    if norm["final"]["base"]:
        rows = robust_rows(norm, pairs, by_group, n_boot)
        w.table(
            "robust_aggregates", rows, list(rows[0]),
            "Robust aggregates (rliable's method): scores normalised per pair as (score - s0)/(plateau - s0) of the "
            "baseline (1 = the baseline's plateau); strata = (task, pair); 95% CIs from "
            f"{n_boot} stratified bootstrap resamples (runs resampled within each stratum, each method on its own)"
            + (f"; left out (baseline never improved): {', '.join(norm['left_out'])}" if norm["left_out"] else ""),
            digits={"Value": 3, "CI low (95%)": 3, "CI high (95%)": 3})
        prof_rows, curve_rows, aggregates = profiles_and_curves(norm, n_boot)
        w.csv("performance_profile", prof_rows)
        w.csv("iqm_curves", curve_rows)
    elif pairs:
        notes.append("robust aggregates, performance profiles and IQM curves left out: no pair's baseline improved "
                     "on its first evaluation (nothing to normalise by)")
    return aggregates, notes


def overhead_table(w: Writer, by_group: dict, per_run: list[dict]) -> None:
    """Overhead (Sec. IV-H): wall-clock and CPU seconds per method, against the base; the compute used."""
    ov = []
    wall = {k: _finite([r["wall_s"] for r in v]) for k, v in by_group.items()}
    cpu = {k: _finite([r["cpu_s"] for r in v]) for k, v in by_group.items()}

    def overhead(ours, theirs, method, base):
        if theirs is None or not len(theirs) or not len(ours) or method == base or _mean(theirs) <= 0:
            return float("nan")
        return (_mean(ours) - _mean(theirs)) / _mean(theirs) * 100

    for (task, method), ws in wall.items():
        base = parent_of(method)
        gh = _finite([r["gpu_hours"] for r in by_group[(task, method)]])
        c = cpu[(task, method)]
        ov.append({"Task": task, "Method": method, "Runs": len(ws), "Wall s mean": _mean(ws),
                   "Wall s sd": float(np.std(ws, ddof=1)) if len(ws) > 1 else float("nan"),
                   "Overhead vs base %": overhead(ws, wall.get((task, base)), method, base),
                   "CPU s mean": _mean(c) if len(c) else float("nan"), "CPU runs": len(c),
                   "CPU overhead vs base %": overhead(c, cpu.get((task, base)), method, base),
                   "GPU-hours mean": _mean(gh) if len(gh) else float("nan")})
    gpu_note = ("GPU-hours: wall-clock of runs with --device cuda (GPU-hours sampled by nvidia-smi are in the grid "
                "manifest)" if any(math.isfinite(r["gpu_hours"]) for r in per_run) else
                "no GPU: every run used the CPU, GPU-hours not applicable")
    cpu_all = _finite([r["cpu_s"] for r in per_run])
    wall_all = _finite([r["wall_s"] for r in per_run])
    w.table("overhead", ov, list(ov[0]), f"Overhead (Sec. IV-H): wall-clock from first reset to "
            f"final update, mean ± sd over seeds, and the CPU seconds of the run's process "
            f"(summary.json cpu_s; the fairer figure when runs shared a loaded machine); "
            f"{gpu_note}")
    w.md.append(f"Compute of the runs used: {len(per_run)} runs, {wall_all.sum() / 3600:.2f} wall-clock hours; "
                    f"{cpu_all.sum() / 3600:.2f} CPU-hours measured for the {len(cpu_all)} runs that record cpu_s"
                    + (f" (the other {len(per_run) - len(cpu_all)} ran before it was recorded)"
                       if len(cpu_all) < len(per_run) else "") + ".\n")
