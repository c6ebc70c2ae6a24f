"""The powered study's test, as results/powered/PLAN.md fixes it.

    python results/powered/analyse.py [--runs results/powered] [--out results/powered/report]

For each of the plan's three pairs: steps-to-80% at the small study's mark (not recomputed from
these runs), the report's two-sided Welch test, Holm over the plan's three pairs (a pair that has not
run yet counts as p = 1, the most a complete family could charge the others), Δsteps% of the
medians with its 95% bootstrap CI, the verdict words (protocol/verdicts.py), the power the seeds
that ran achieve against the paper's 29.4% with the spreads observed here, and the second reading
(the first evaluation at or above the mark) beside it. A pair whose seeds are not all finished is
marked "interim" with the seeds that ran; the verdict is the plan's only once every planned seed
has run. Writes verdicts.csv, verdicts.md and per_run.csv; the same runs give the same bytes.
"""
from __future__ import annotations

import argparse
import csv
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

from protocol import endpoints as ep          # noqa: E402
from protocol import stats as st              # noqa: E402
from protocol import verdicts as vd           # noqa: E402

PER_RUN_COLS = ["task", "method", "seed", "steps_to_80", "crossed", "steps_first_eval", "final_score",
                "evaluations", "cpu_s"]
COLS = ["task", "pair", "status", "n_base", "n_h", "n_planned", "mark", "base_steps_median", "h_steps_median",
        "d_steps_pct", "d_steps_lo", "d_steps_hi", "p_welch_steps", "holm_p_steps", "verdict",
        "power_achieved", "detectable_steps_pct", "d_first_pct", "d_first_lo", "d_first_hi", "p_welch_first",
        "verdict_first"]


def _plan():
    spec = importlib.util.spec_from_file_location("powered_plan", HERE / "plan.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def per_run(runs_root: Path, rows_plan: list[dict]) -> list[dict]:
    runs, _ = ep.discover(runs_root)
    marks = {r["task"]: r for r in rows_plan}
    out = []
    for run in sorted(runs, key=lambda r: (list(marks).index(r.task) if r.task in marks else 99, r.method, r.seed)):
        if run.task not in marks or run.tag:
            continue
        mark, budget = marks[run.task]["threshold"], marks[run.task]["budget"]
        steps80, crossed = ep.steps_to_threshold(run.steps, run.returns, mark, budget)
        first, _ = ep.steps_first_evaluation(run.steps, run.returns, mark, budget)
        cpu = run.summary.get("cpu_s")
        out.append({"task": run.task, "method": run.method, "seed": run.seed, "steps_to_80": steps80,
                    "crossed": crossed, "steps_first_eval": first, "final_score": ep.final_score(run.returns),
                    "evaluations": len(run.steps), "cpu_s": float(cpu) if cpu is not None else float("nan")})
    return out


def verdict_rows(runs: list[dict], rows_plan: list[dict], cut: float, n_boot: int = st.N_BOOT) -> list[dict]:
    rows = []
    for p in rows_plan:
        base, h = p["pair"].split("→")
        arm = {m: [r for r in runs if r["task"] == p["task"] and r["method"] == m] for m in (base, h)}
        if not arm[base] or not arm[h]:
            continue
        b = np.array([r["steps_to_80"] for r in arm[base]])
        hh = np.array([r["steps_to_80"] for r in arm[h]])
        fb = np.array([r["steps_first_eval"] for r in arm[base]])
        fh = np.array([r["steps_first_eval"] for r in arm[h]])
        lo, hi = st.bootstrap_ci(vd._reduction, b, hh, n_resamples=n_boot)
        flo, fhi = st.bootstrap_ci(vd._reduction, fb, fh, n_resamples=n_boot)
        complete = len(b) >= p["n"] and len(hh) >= p["n"]
        rows.append({"task": p["task"], "pair": p["pair"], "status": "complete" if complete else "interim",
                     "n_base": len(b), "n_h": len(hh), "n_planned": p["n"], "mark": p["threshold"],
                     "base_steps_median": float(np.median(b)), "h_steps_median": float(np.median(hh)),
                     "d_steps_pct": float(vd._reduction(b, hh)), "d_steps_lo": lo, "d_steps_hi": hi,
                     "p_welch_steps": st.welch_p(b, hh),
                     "sd_b": float(np.std(b, ddof=1)) if len(b) > 1 else float("nan"),
                     "sd_h": float(np.std(hh, ddof=1)) if len(hh) > 1 else float("nan"),
                     "mean_b": float(np.mean(b)),
                     "d_first_pct": float(vd._reduction(fb, fh)), "d_first_lo": flo, "d_first_hi": fhi,
                     "p_welch_first": st.welch_p(fb, fh), "verdict_first": vd.verdict(flo, fhi, None, 100 * cut)})
    # Holm over the plan's three pairs: a pair without runs yet counts as p = 1, which gives each
    # pair that has run the largest adjusted p the complete family could give it (m x its p first)
    adjusted = st.holm([r["p_welch_steps"] for r in rows] + [1.0] * (len(rows_plan) - len(rows)))[:len(rows)]
    alpha = vd.ALPHA / len(rows_plan)           # the plan's level: Holm's first step over its three pairs
    for r, adj in zip(rows, adjusted):
        r["holm_p_steps"] = float(adj)
        r["verdict"] = vd.verdict(r["d_steps_lo"], r["d_steps_hi"], float(adj), 100 * cut)
        r["power_achieved"] = vd.welch_power(cut * r["mean_b"], r["sd_b"], r["sd_h"], r["n_base"], r["n_h"], alpha)
        r["detectable_steps_pct"] = 100 * vd.detectable(r["sd_b"], r["sd_h"], r["n_base"], r["n_h"], alpha) / r["mean_b"]
    return rows


def _cell(v) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def _write_csv(path: Path, rows: list[dict], cols: list[str]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r[c]) for c in cols])


def _f(v: float, d: int = 1) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{d}f}"


def markdown(rows: list[dict], cut: float) -> str:
    lines = [f"### The powered study: steps-to-80% at the small study's marks, against the paper's {100 * cut:.1f}%",
             "",
             "| Task | Pair | status | n (planned) | ΔSteps80 % [95% CI] | Holm p | verdict | power achieved | "
             "detectable % | first evaluation: Δ % [95% CI] | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['pair']} | {r['status']} | {r['n_base']}/{r['n_h']} ({r['n_planned']}) | "
                     f"{_f(r['d_steps_pct'])} [{_f(r['d_steps_lo'])}, {_f(r['d_steps_hi'])}] | "
                     f"{_f(r['holm_p_steps'], 3)} | {r['verdict']} | {_f(r['power_achieved'], 2)} | "
                     f"{_f(r['detectable_steps_pct'])} | {_f(r['d_first_pct'])} [{_f(r['d_first_lo'])}, "
                     f"{_f(r['d_first_hi'])}] | {r['verdict_first']} |")
    lines += ["", "shown: the CI excludes 0 and Holm's p < 0.05; consistent with: the paper's figure lies inside "
              "the CI; refuted: outside it. Power achieved: of the planned Welch test at 0.05 / 3 against the "
              "paper's cut, with the spreads observed here. Detectable: the smallest cut (% of the base mean) "
              "these seeds detect with 80% power. Interim: not every planned seed has run; the plan's verdict "
              "is the complete row's.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=str(HERE), help="the study's run folders")
    ap.add_argument("--out", default=str(HERE / "report"), help="where verdicts.csv/.md and per_run.csv go")
    ns = ap.parse_args(argv)
    plan = _plan()
    rows_plan = plan.plan()
    runs = per_run(Path(ns.runs), rows_plan)
    rows = verdict_rows(runs, rows_plan, plan.PAPER_CUT)
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / "per_run.csv", runs, PER_RUN_COLS)
    _write_csv(out / "verdicts.csv", rows, COLS)
    (out / "verdicts.md").write_text(markdown(rows, plan.PAPER_CUT))
    print(markdown(rows, plan.PAPER_CUT))
    return 0


if __name__ == "__main__":
    sys.exit(main())
