"""The tuning protocol of Sec. IV-I / Table 1: the pre-registered beta0 x lambda grid of each
H-variant (and optionally the baselines' own knobs) on two held-out seeds, the choice by median
steps-to-80% reduction, and for tasks with two predicates the alpha splits at the chosen point.
"""
from __future__ import annotations

import itertools
from pathlib import Path
from typing import Sequence

import numpy as np

from protocol.jobs import Job, _csv, _registry
from protocol.runners import run_grid
from protocol.studies import STRENGTH_GRID
from runkeeper.cli import UsageError
from runkeeper.files import write_json_atomic
from runkeeper.runlog import run_dir

# Sec. IV-I / Table 1: the pre-registered search grid (STRENGTH_GRID), on two seeds that are not among the ten
TUNE_SEEDS = (1, 2)
ALPHA_SPLITS = ("0.25,0.75", "0.75,0.25")        # only for tasks with J = 2 predicates


def tune_jobs(h_algo: str, task: str, flags: Sequence[str], seeds: Sequence[int] = TUNE_SEEDS) -> list[Job]:
    """The base algorithm and the 4 x 4 beta0 x lambda grid of an H-variant on the held-out seeds."""
    base = h_algo[2:]
    jobs = [Job(base, task, s, "", tuple(flags)) for s in seeds]
    for b, lam in itertools.product(STRENGTH_GRID, STRENGTH_GRID):
        tag = f"tune-b{b:g}-l{lam:g}"
        jobs += [Job(h_algo, task, s, tag, tuple(flags) + ("--beta0", f"{b:g}", "--lam", f"{lam:g}")) for s in seeds]
    return jobs


def select_config(out: Path, task: str, base: str, candidates: dict[str, tuple[str, ...]],
                  seeds: Sequence[int]) -> dict:
    """Table 1's criterion: the candidate with the largest median steps-to-80% reduction over the
    held-out seeds (threshold from the base algorithm's curve on the same seeds); ties go to the
    higher median final score, then to the first candidate listed."""
    from protocol import endpoints as ep
    try:
        base_runs = [ep.load_run(run_dir(out, task, base, s)) for s in seeds]
    except ep.RunFolderError as exc:                   # e.g. a baseline run that failed: no threshold to tune on
        raise UsageError(f"--tune: the baseline {base} on {task} cannot be used ({exc}); rerun it with --fresh") from None
    thr = ep.baseline_threshold(base_runs)
    base_med = float(np.median([ep.run_endpoints(r, thr)["steps_to_80"] for r in base_runs]))
    rows = []
    for tag, flags in candidates.items():
        algo, _, t = tag.partition("+")
        try:
            runs = [ep.load_run(run_dir(out, task, algo, s, t)) for s in seeds]
        except ep.RunFolderError as exc:
            rows.append({"candidate": tag, "flags": list(flags), "error": str(exc)})
            continue
        e = [ep.run_endpoints(r, thr) for r in runs]
        med = float(np.median([x["steps_to_80"] for x in e]))
        rows.append({"candidate": tag, "flags": list(flags), "median_steps_to_80": med,
                     "reduction_pct": (base_med - med) / base_med * 100 if base_med > 0 else float("nan"),
                     "median_final": float(np.median([x["final_score"] for x in e]))})
    ok = [r for r in rows if "error" not in r]
    if not ok:
        raise RuntimeError(f"tuning {task}: no candidate finished")
    best = max(ok, key=lambda r: (np.nan_to_num(r["reduction_pct"], nan=-np.inf), r["median_final"]))
    return {"task": task, "base": base, "seeds": list(seeds), "threshold": thr.value,
            "base_median_steps_to_80": base_med, "candidates": rows, "chosen": best}


def parse_knobs(text: str) -> list[tuple[str, list[str]]]:
    """``"learning-rate=1e-4,3e-4;ent-coef=0,0.01"`` -> [("learning-rate", ["1e-4", "3e-4"]), ...]."""
    knobs = []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        name, eq, vals = part.partition("=")
        values = _csv(vals)
        if not eq or not name.strip() or not values:
            raise UsageError(f"--tune-base: expected FLAG=v1,v2[;FLAG=v1,v2], got {part!r}")
        knobs.append((name.strip().removeprefix("--"), values))
    return knobs


def base_tune_jobs(base: str, task: str, flags: Sequence[str], knobs: Sequence[tuple[str, list[str]]],
                   seeds: Sequence[int] = TUNE_SEEDS) -> list[Job]:
    """The baseline's own knobs, with the same seeds and budget as the H-variant's grid (Sec. IV-I)."""
    jobs = []
    for combo in itertools.product(*[[(name, v) for v in values] for name, values in knobs]):
        tag = "tune-" + "-".join(f"{name}{v}" for name, v in combo)
        extra = tuple(x for name, v in combo for x in (f"--{name}", v))
        jobs += [Job(base, task, s, tag, tuple(flags) + extra) for s in seeds]
    return jobs


def run_tuning(h_algos: Sequence[str], tasks: Sequence[str], flags: Sequence[str], out: Path, workers: int,
               backend: str, ray_address: str | None, entry: Path, argv: Sequence[str], report=print,
               base_knobs: Sequence[tuple[str, list[str]]] = ()) -> int:
    """Stage 1: beta0 x lambda (and the baselines' own knobs, ``--tune-base``); stage 2 (tasks with
    J = 2 predicates): the alpha splits at the chosen point.  Writes ``<out>/tuning.json`` with
    every candidate's numbers and the choice."""
    out = Path(out)
    stage1 = [j for a in h_algos for t in tasks for j in tune_jobs(a, t, flags)]
    base_jobs = [j for a in dict.fromkeys(h[2:] for h in h_algos) for t in tasks
                 for j in base_tune_jobs(a, t, flags, base_knobs)] if base_knobs else []
    outcomes = run_grid(stage1 + base_jobs, out, workers, backend, ray_address, entry, argv,
                        {"tuning": "stage 1"}, report)
    base_choices = []
    for a, t in dict.fromkeys((j.algo, j.task) for j in base_jobs):
        cands = {a: ()}                           # the defaults are a candidate too
        cands.update({j.method: j.flags for j in base_jobs if j.algo == a and j.task == t and j.seed == TUNE_SEEDS[0]})
        base_choices.append({**select_config(out, t, a, cands, TUNE_SEEDS), "algo": a})
    choices, n_pred = [], {}
    for t in tasks:
        try:
            n_pred[t] = len(_registry().get_task(t).predicate_names)
        except Exception:
            n_pred[t] = 0
    stage2 = []
    for a, t in itertools.product(h_algos, tasks):
        cands = {j.method: j.flags for j in stage1 if j.algo == a and j.task == t and j.tag and j.seed == TUNE_SEEDS[0]}
        choice = select_config(out, t, a[2:], cands, TUNE_SEEDS)
        choice["algo"] = a
        choices.append(choice)
        if n_pred[t] == 2:
            best = tuple(choice["chosen"]["flags"])
            for split in ALPHA_SPLITS:
                tag = choice["chosen"]["candidate"].partition("+")[2] + "-a" + split.replace("0.", "").replace(",", "-")
                stage2 += [Job(a, t, s, tag, best + ("--alpha", split)) for s in TUNE_SEEDS]
    if stage2:
        outcomes += run_grid(stage2, out, workers, backend, ray_address, entry, argv, {"tuning": "stage 2"}, report)
        for c in choices:
            if n_pred[c["task"]] != 2:
                continue
            cands = {c["chosen"]["candidate"]: tuple(c["chosen"]["flags"])}
            cands.update({j.method: j.flags for j in stage2 if j.algo == c["algo"] and j.task == c["task"]
                          and j.seed == TUNE_SEEDS[0]})
            c["alpha_stage"] = select_config(out, c["task"], c["algo"][2:], cands, TUNE_SEEDS)
            c["chosen"] = c["alpha_stage"]["chosen"]
    write_json_atomic(out / "tuning.json", {"protocol": "Sec. IV-I / Table 1: median steps-to-80% reduction "
                                                        "on held-out seeds", "grid": list(STRENGTH_GRID),
                                            "choices": choices, "baseline_choices": base_choices,
                                            "baseline_knobs": [list(k) for k in base_knobs]})
    for c in base_choices:
        report(f"tuning {c['algo']} (baseline knobs) on {c['task']}: chose {c['chosen']['candidate']} "
               f"(median steps-to-80% reduction {c['chosen']['reduction_pct']:.1f}% over its defaults)")
    for c in choices:
        report(f"tuning {c['algo']} on {c['task']}: chose {' '.join(c['chosen']['flags'][-4:])} "
               f"(median steps-to-80% reduction {c['chosen']['reduction_pct']:.1f}%)")
    report(f"tuning record: {out / 'tuning.json'}")
    return 1 if any(o.status == "failed" for o in outcomes) else 0
