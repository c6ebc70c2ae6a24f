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
Figures (each a PDF and a 300-dpi PNG, captioned in report.md): convergence curves (Fig. 2),
ablations vs beta0 / lambda (Fig. 3), per-task steps-to-80% reduction (Fig. 4), IQM
sample-efficiency curves (Fig. 5), performance profiles (Fig. 6), and from the runs' audit logs (audit.jsonl) the log-odds contributions by component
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

Where each part lives: protocol/comparisons.py (who is compared with whom, ``compare``, the primary
pairs and the Holm families), protocol/aggregates.py (Table 2's intervals and the robust
aggregates), protocol/tables.py (the output helpers and every table), protocol/figures.py (every
figure); this module reads the folders, computes the endpoints and calls them in the order of
report.md.
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path
from typing import Sequence

from protocol import endpoints as ep
from protocol import stats as st
from protocol import components, tables, verdicts
from protocol.comparisons import adjust, assign_families, choose_primary, compare_all, parent_of
from protocol.figures import make_figures
from protocol.figures import section as figures_section
from protocol.tables import DETAIL_COLS, PER_RUN_COLS, Writer, _families_text
from runkeeper.cli import UsageError

FAMILIES = ("paper", "full")


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--report-out: {str(out)!r} is a file; give a folder for the tables and figures "
                         "(it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--report-out: cannot create the folder {str(out)!r} ({exc.strerror or exc}); "
                         "give a writable folder") from None


def _check_arguments(runs_dir: Path, out_dir: str | Path | None, n_boot: int, family: str) -> Path:
    """The report's folder, once the family, the resamples and the runs folder are known good."""
    if family not in FAMILIES:
        raise UsageError(f"--family: expected one of {', '.join(FAMILIES)}, got {family!r} (paper: each task's "
                         "primary pair x 3 endpoints, as Sec. VI; full: every pair x 3 endpoints)")
    if int(n_boot) < 100:
        raise UsageError(f"--n-boot: expected at least 100 bootstrap resamples, got {n_boot}")
    if not runs_dir.is_dir():
        what = "is a file, not a folder" if runs_dir.exists() else "no such folder"
        raise UsageError(f"--report: {what} {str(runs_dir)!r}; give the --out folder of a grid")
    out = Path(out_dir) if out_dir else runs_dir / "report"
    if out.exists() and not out.is_dir():
        _check_out(out)
    for folder in (out.resolve(), *out.resolve().parents):
        if _is_run_folder(folder):
            raise UsageError(f"--report-out: {str(out)!r} is inside the run folder {str(folder)!r}, which the "
                             "report must not write into; give a folder of its own, e.g. RUNS_DIR/report")
    return out


def _is_run_folder(folder: Path) -> bool:
    """A run's folder (runkeeper/runlog.py): its summary.json, or the config.json and evals.csv of a run
    that has not ended."""
    return (folder / "summary.json").is_file() or ((folder / "config.json").is_file()
                                                   and (folder / "evals.csv").is_file())


def _usable_runs(runs_dir: Path) -> tuple[list[ep.RunRecord], list[str], list[str]]:
    """(the finished runs used, what was left out and why, warnings); refused when no run is left."""
    runs, left_out = ep.discover(runs_dir)
    runs, short, notes = ep.screen_lengths(runs)
    left_out += short
    for r in runs:
        left_out += [f"{r.label}: {d}; that evaluation left out" for d in r.dropped]
    if not runs:
        raise UsageError(f"--report: no finished run (a <task>/<algo>/seed<k>/summary.json with status 'finished') "
                         f"under {str(runs_dir)!r}"
                         + (f"; {len(left_out)} folder(s) left out, e.g. {left_out[0]}" if left_out else ""))
    return runs, left_out, notes


def _groups(runs: list[ep.RunRecord]) -> dict[tuple[str, str], list[ep.RunRecord]]:
    """(task, method) -> its runs by seed, the groups in sorted order."""
    groups: dict[tuple[str, str], list[ep.RunRecord]] = defaultdict(list)
    for r in runs:
        groups[(r.task, r.method)].append(r)
    for k in groups:
        groups[k].sort(key=lambda r: r.seed)
    return dict(sorted(groups.items()))


def _endpoints(groups: dict, notes: list[str], left_out: list[str]) -> tuple[dict, list[dict], dict]:
    """Each task's thresholds from its baselines, then every run's endpoints: (thresholds, the rows
    of per_run.csv, (task, method) -> its rows); warnings and left-out groups are appended in place."""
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
    return thresholds, per_run, by_group


def _heading(runs_dir: Path, runs: list, left_out: list[str], groups: dict, n_boot: int, fam_info: dict) -> str:
    """The top of report.md: what was used, the readings of Sec. V-D and VI, the sign convention."""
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
    return "\n".join(md_parts)


def build(runs_dir: str | Path, out_dir: str | Path | None = None, n_boot: int = st.N_BOOT,
          figures: bool = True, family: str = "paper") -> dict:
    """Write every table and figure; return {"out", "files", "left_out", "notes", "comparisons", "families"}."""
    runs_dir = Path(runs_dir)
    out = _check_arguments(runs_dir, out_dir, n_boot, family)
    runs, left_out, notes = _usable_runs(runs_dir)
    _check_out(out)
    groups = _groups(runs)
    thresholds, per_run, by_group = _endpoints(groups, notes, left_out)
    w = Writer(out)
    w.table("per_run", per_run, PER_RUN_COLS, "Per run (the runs used)", in_report=False)

    comps, more_notes, more_left_out = compare_all(groups, by_group, thresholds, n_boot)
    left_out += more_left_out
    notes = list(dict.fromkeys(notes + more_notes))          # each warning once
    choose_primary(comps)
    assign_families(comps, family)
    fam_info = adjust(comps)
    w.csv("comparisons", comps, DETAIL_COLS)
    pairs = [c for c in comps if c["kind"] == "pair"]

    w.md.append(_heading(runs_dir, runs, left_out, groups, n_boot, fam_info))
    tables.table2(w, pairs, by_group, fam_info, n_boot)
    tables.domain_tables(w, pairs, fam_info)
    tables.secondary_tables(w, comps, fam_info)
    tables.tests_table(w, comps, fam_info)
    verdicts.table(w, pairs, per_run, n_boot)
    component_rows, more_notes = components.table(w, groups)
    notes += more_notes
    tables.ablation_matrix(w, comps, pairs, groups)
    tables.robustness_table(w, comps, fam_info)
    aggregates, more_notes = tables.robust_tables(w, pairs, thresholds, by_group, groups, n_boot)
    notes += more_notes
    tables.overhead_table(w, by_group, per_run)
    if figures:
        figs, fig_notes = make_figures(out, groups, thresholds, comps, n_boot, aggregates)
        figs += components.figure(out, component_rows)
        w.files += [f for d in figs for f in (d.png, d.pdf)]
        notes += fig_notes
        w.md.append(figures_section(figs, fig_notes))
    if left_out:
        w.md.append("### Left out\n\n" + "\n".join(f"- {n}" for n in left_out) + "\n")
    if notes:
        w.md.append("### Warnings\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    w.text("report.md", "\n".join(w.md))
    return {"out": str(out), "files": w.files, "left_out": left_out, "notes": notes, "comparisons": comps,
            "families": fam_info}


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
