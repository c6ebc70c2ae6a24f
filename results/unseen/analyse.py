"""The memory's two readings of an unvisited (s, a) slot, measured: ``--unseen zero`` (the default)
against ``--unseen shrink`` (hp_hr/memory.py), from the runs of ``--protocol unseen``.

    python run.py --protocol unseen --workers 2 --out results/unseen      # the runs (resumable)
    python results/unseen/analyse.py [--runs results/unseen] [--out results/unseen/report]

For each task's H-variant and reading, over its seeds: the four sub-scores' correlations, clip
shares and the share of decisions on never-visited slots (protocol/components.py, read per run from
its audit trail and kept beside it as ``components.json``, so the committed bundle needs no audit
file), and the three endpoints of the small study: steps to the small study's mark for the task
(results/powered/plan.py; interpolated, and the first evaluation at or above it beside it), the
final score (mean of the last five evaluations) and its stability over seeds (sd / |mean|). shrink
against zero: Δsteps% of the medians and Δfinal% of the means, each with a 95% bootstrap CI, and
Welch's p, descriptive (five seeds a reading; no family). A zero-reading run whose seed the powered
study also ran should repeat it bit for bit (its evals.csv without the time columns);
``repeats_powered`` says whether it did. The same runs give the same bytes.
"""
from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

from protocol import components as cp      # noqa: E402
from protocol.comparisons import _final_change, _mean   # noqa: E402
from protocol import endpoints as ep       # noqa: E402
from protocol import stats as st           # noqa: E402
from protocol import verdicts as vd        # noqa: E402
from protocol.tables import write_csv      # noqa: E402
from protocol.studies import UNSEEN_READINGS, UNSEEN_TASKS   # noqa: E402

COMPONENTS_FILE = "components.json"
TIME_COLUMNS = ("wall_s", "sps", "eval_s")
TERM_COLS = cp.PAIRS + [f"clip_{k}" for k in cp.NAMES] + ["unseen"]
PER_RUN_COLS = (["task", "reading", "seed", "steps_to_80", "crossed", "steps_first_eval", "final_score",
                 "decisions"] + TERM_COLS + ["repeats_powered"])
SUMMARY_COLS = (["task", "reading", "n", "mark", "steps_median", "first_eval_median", "final_mean", "final_sd",
                 "stability"] + TERM_COLS + ["merged_pairs", "repeats_powered"])
COMPARE_COLS = ["task", "n_zero", "n_shrink", "d_steps_pct", "d_steps_lo", "d_steps_hi", "p_welch_steps",
                "d_final_pct", "d_final_lo", "d_final_hi", "p_welch_final"]


def marks() -> dict[str, dict]:
    spec = importlib.util.spec_from_file_location("powered_plan", REPO / "results" / "powered" / "plan.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return {r["task"]: r for r in mod.plan()}


def components_of(folder: Path) -> dict | None:
    """The run's component summary: from its audit trail when the folder has one (and then written to
    ``components.json``), else the ``components.json`` the bundle kept; None without either."""
    audit, kept = folder / "audit.jsonl", folder / COMPONENTS_FILE
    if audit.is_file():
        terms, counts = cp.read_decisions(audit)
        summary = cp.summary(terms, counts)
        kept.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
        return summary
    return json.loads(kept.read_text()) if kept.is_file() else None


def _evals(path: Path) -> list[list[str]]:
    rows = list(csv.reader(path.open()))
    keep = [i for i, c in enumerate(rows[0]) if c not in TIME_COLUMNS]
    return [[r[i] for i in keep] for r in rows]


def repeats_powered(run) -> float:
    """1.0 where a zero-reading run repeats the powered study's run of its seed, 0.0 where it does
    not, NaN where there is nothing to compare (shrink, or no powered run of the seed)."""
    other = REPO / "results" / "powered" / run.task / run.algo / f"seed{run.seed}" / "evals.csv"
    if run.tag != "zero" or not other.is_file():
        return math.nan
    return float(_evals(Path(run.path) / "evals.csv") == _evals(other))


def per_run(runs_root: Path) -> list[dict]:
    runs, _ = ep.discover(runs_root)
    plan = marks()
    out = []
    order = {t: i for i, t in enumerate(UNSEEN_TASKS)}
    for run in sorted(runs, key=lambda r: (order.get(r.task, 99), r.tag, r.seed)):
        if run.task not in UNSEEN_TASKS or run.tag not in UNSEEN_READINGS or run.algo != UNSEEN_TASKS[run.task]:
            continue
        mark, budget = plan[run.task]["threshold"], plan[run.task]["budget"]
        steps80, crossed = ep.steps_to_threshold(run.steps, run.returns, mark, budget)
        first, _ = ep.steps_first_evaluation(run.steps, run.returns, mark, budget)
        comp = components_of(Path(run.path)) or {}
        out.append({"task": run.task, "reading": run.tag, "seed": run.seed, "steps_to_80": steps80,
                    "crossed": crossed, "steps_first_eval": first, "final_score": ep.final_score(run.returns),
                    "decisions": int(comp.get("decisions", 0)),
                    **{c: float(comp.get(c, math.nan)) for c in TERM_COLS}, "repeats_powered": repeats_powered(run)})
    return out


def summaries(rows: list[dict]) -> tuple[list[dict], list[dict]]:
    plan = marks()
    out, comp = [], []
    for task in UNSEEN_TASKS:
        arms = {r: [x for x in rows if x["task"] == task and x["reading"] == r] for r in UNSEEN_READINGS}
        for reading, rs in arms.items():
            if not rs:
                continue
            finals = [x["final_score"] for x in rs]
            terms = {c: _mean([x[c] for x in rs]) for c in TERM_COLS}
            reps = [x["repeats_powered"] for x in rs if math.isfinite(x["repeats_powered"])]
            out.append({"task": task, "reading": reading, "n": len(rs), "mark": plan[task]["threshold"],
                        "steps_median": float(np.median([x["steps_to_80"] for x in rs])),
                        "first_eval_median": float(np.median([x["steps_first_eval"] for x in rs])),
                        "final_mean": float(np.mean(finals)),
                        "final_sd": float(np.std(finals, ddof=1)) if len(finals) > 1 else math.nan,
                        "stability": ep.stability(finals), **terms,
                        "merged_pairs": sum(math.isfinite(terms[p]) and abs(terms[p]) > cp.MERGED for p in cp.PAIRS),
                        "repeats_powered": f"{int(sum(reps))}/{len(reps)}" if reps else ""})
        z, s = arms["zero"], arms["shrink"]
        if len(z) > 1 and len(s) > 1:
            bz, bs = np.array([x["steps_to_80"] for x in z]), np.array([x["steps_to_80"] for x in s])
            fz, fs = np.array([x["final_score"] for x in z]), np.array([x["final_score"] for x in s])
            lo, hi = st.bootstrap_ci(vd._reduction, bz, bs)
            flo, fhi = st.bootstrap_ci(_final_change, fz, fs)
            comp.append({"task": task, "n_zero": len(z), "n_shrink": len(s), "d_steps_pct": float(vd._reduction(bz, bs)),
                         "d_steps_lo": lo, "d_steps_hi": hi, "p_welch_steps": st.welch_p(bz, bs),
                         "d_final_pct": float(_final_change(fz, fs)), "d_final_lo": flo, "d_final_hi": fhi,
                         "p_welch_final": st.welch_p(fz, fs)})
    return out, comp


def _f(v: float, d: int = 2, sign: bool = False) -> str:
    return "n/a" if not math.isfinite(v) else (f"{v:+.{d}f}" if sign else f"{v:.{d}f}")


def markdown(summary: list[dict], compare: list[dict]) -> str:
    lines = ["### --unseen zero against shrink: the sub-scores' correlations (mean over seeds) and the endpoints", "",
             "| task | reading | n | " + " | ".join(p[2:].replace("_", "–") for p in cp.PAIRS) + " | unseen share | "
             "pairs above 0.8 | steps to the mark (median) | final (mean ± sd) | stability | repeats powered |",
             "|---|---|---|" + "---|" * len(cp.PAIRS) + "---|---|---|---|---|---|"]
    for r in summary:
        lines.append(f"| {r['task']} | {r['reading']} | {r['n']} | "
                     + " | ".join(_f(r[p], sign=True) for p in cp.PAIRS)
                     + f" | {_f(r['unseen'])} | {r['merged_pairs']} | {r['steps_median']:.0f} | "
                       f"{r['final_mean']:.3g} ± {_f(r['final_sd'], 3) if r['final_sd'] < 10 else _f(r['final_sd'], 0)} | "
                       f"{_f(r['stability'])} | {r['repeats_powered'] or 'n/a'} |")
    lines += ["", "| task | n (zero, shrink) | Δsteps % shrink vs zero [95% CI] | Welch p | Δfinal % [95% CI] | Welch p |",
              "|---|---|---|---|---|---|"]
    for c in compare:
        lines.append(f"| {c['task']} | {c['n_zero']}, {c['n_shrink']} | {_f(c['d_steps_pct'], 1)} "
                     f"[{_f(c['d_steps_lo'], 1)}, {_f(c['d_steps_hi'], 1)}] | {_f(c['p_welch_steps'], 3)} | "
                     f"{_f(c['d_final_pct'], 1)} [{_f(c['d_final_lo'], 1)}, {_f(c['d_final_hi'], 1)}] | "
                     f"{_f(c['p_welch_final'], 3)} |")
    lines += ["", "Δsteps: (zero median - shrink median) / zero median (positive: shrink reaches the mark sooner); "
              "Δfinal: (shrink mean - zero mean) / |zero mean|. Descriptive: five seeds a reading, no Holm family. "
              "n/a: too few seeds, or a CI whose resamples include a zero median (a seed that scores above the mark "
              "at its first evaluation reads 0 steps). unseen share: decisions whose chosen slot the memory had never "
              "visited.", ""]
    return "\n".join(lines)


def figure(rows: list[dict], out: Path) -> Path | None:
    """fig_unseen.png / .pdf: per task, each seed's six correlations under zero and shrink (dots, the
    mean a bar), and each seed's final score (right column). None without both readings anywhere."""
    tasks = [t for t in UNSEEN_TASKS if {r["reading"] for r in rows if r["task"] == t} >= set(UNSEEN_READINGS)]
    if not tasks:
        return None
    from protocol import figures
    with figures.print_style():
        import matplotlib.pyplot as plt
        fig, axes = plt.subplots(len(tasks), 2, figsize=(7.2, 2.3 * len(tasks)), squeeze=False,
                                 gridspec_kw={"width_ratios": [4, 1]}, constrained_layout=True)
        colours = {"zero": "#4c72b0", "shrink": "#dd8452"}
        for (ax, bx), task in zip(axes, tasks):
            for k, reading in enumerate(UNSEEN_READINGS):
                rs = [r for r in rows if r["task"] == task and r["reading"] == reading]
                for i, pair in enumerate(cp.PAIRS):
                    x = i + (k - 0.5) * 0.36
                    vals = [r[pair] for r in rs if math.isfinite(r[pair])]
                    ax.bar(x, _mean(vals), width=0.34, color=colours[reading], alpha=0.45,
                           label=f"--unseen {reading}" if i == 0 else None)
                    ax.plot([x] * len(vals), vals, "o", ms=2.5, color=colours[reading])
                bx.plot([k] * len(rs), [r["final_score"] for r in rs], "o", ms=3, color=colours[reading])
            for y in (-cp.MERGED, cp.MERGED):
                ax.axhline(y, color="grey", lw=0.6, ls="--")
            ax.axhline(0, color="black", lw=0.6)
            ax.set_xticks(range(len(cp.PAIRS)), [p[2:].replace("_", "–") for p in cp.PAIRS])
            ax.set_ylim(-1, 1)
            ax.set_ylabel("Pearson r")
            ax.set_title(f"{task} {UNSEEN_TASKS[task]}")
            bx.set_xticks(range(len(UNSEEN_READINGS)), UNSEEN_READINGS)
            bx.set_xlim(-0.6, len(UNSEEN_READINGS) - 0.4)
            bx.set_title("final score")
        axes[0][0].legend(loc="upper right", frameon=False)
        path = out / "fig_unseen.png"
        figures._save_fig(fig, path)
        plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(HERE), help="the study's run folders")
    ap.add_argument("--out", default=str(HERE / "report"), help="where unseen.csv, unseen.md and per_run.csv go")
    ns = ap.parse_args(argv)
    rows = per_run(Path(ns.runs))
    summary, compare = summaries(rows)
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "per_run.csv", rows, PER_RUN_COLS)
    write_csv(out / "unseen.csv", summary, SUMMARY_COLS)
    write_csv(out / "compare.csv", compare, COMPARE_COLS)
    text = markdown(summary, compare)
    (out / "unseen.md").write_text(text)
    figure(rows, out)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
