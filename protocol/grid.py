"""Grids of runs: several algorithms x tasks x seeds in one call, the paper's protocol, the tuning
protocol of Sec. IV-I / Table 1 and the ablations of Sec. IV-G and Sec. VIII-A.

    python run.py --algo ppo,h-ppo --env MiniGrid-DoorKey-5x5 --seeds 0,7,13 --total-steps 50000
    python run.py --protocol paper                         # 10 tasks x pairs x 10 seeds, paper budgets
    python run.py --protocol quick --workers 2             # minutes on a laptop
    python run.py --algo ppo,h-ppo --env CartPole-v1 --ablation beta-grid,lambda-grid
    python run.py --algo h-ppo --env CartPole-v1 --tune --total-steps 20000 --tune-base "ent-coef=0,0.01"
    python run.py --report runs --report-out report

Every run is its own process, ``python run.py --algo A --env T --seed S --out OUT [--tag X]
[flags] --quiet``, started by a pool of ``--workers`` threads (local backend, at most
MAX_WORKERS_PER_CORE per core) or as a Ray task with one CPU (``--backend ray``; one GPU too when
the flags say ``--device cuda``).  ``protocol`` imports no algorithm: the runs reach them through
run.py.

This module is the command line; the parts live beside it: protocol/jobs.py (a run of the grid,
and resuming: which runs are finished with the same configuration and are skipped, which are
continued from a checkpoint or started over with ``--fresh``), protocol/studies.py (the ablations
and the ``--protocol`` studies), protocol/runners.py (the local and Ray runners, signals, the
manifest), protocol/tuning.py (Sec. IV-I) and protocol/cost.py (the CPU time of a dry run and of
``--hours``).

A grid that dies leaves its runs going (they finish; the next grid skips them); Ctrl-C (SIGINT),
SIGTERM or SIGHUP to the grid stops each running run with a checkpoint and starts no queued run,
and the same command continues them.  Jobs that map to the same folder are run once.  A crashing
run is reported with the tail of its stderr and the others go on; the exit status is 1 if any run
failed.

Each grid writes ``<out>/manifest.json`` (and a timestamped copy under ``<out>/_grid/``): the exact
command, versions, git commit, machine, seeds, and every job with its outcome; the stdout/stderr of
each run is kept in ``<out>/_grid/logs/``.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Sequence

from protocol.jobs import RUN_PY, Job, _dedupe, _registry, check_algorithms, done_status, parse_seeds
from protocol.runners import RAY_PIN, run_grid
from protocol.studies import ABLATIONS, PROTOCOLS, ablation_variants, drop_unavailable, expand, protocol_jobs
from protocol.tuning import parse_knobs, run_tuning, tune_jobs
from runkeeper.cli import UsageError

MAX_WORKERS_PER_CORE = 4          # --workers with the local backend: at most this many runs per core
SHARED_FLAGS = ("--algo", "--env", "--out", "-h", "--help")     # flags a single run has too
REPORT_FLAGS = ("--report", "--report-out", "--report-family", "--out", "--threads")


# --------------------------------------------------------------------------------------------
# Command line (run.py hands over argv when is_grid_command says so)
# --------------------------------------------------------------------------------------------

def is_grid_command(argv: Sequence[str], algo: str, env: str) -> bool:
    """Whether run.py's arguments ask for a grid: several names in --algo or --env (a trailing comma
    too, which main then refuses), or a flag that only a grid has (--seeds, --ablation, --dry-run, ...)."""
    own = {o for a in _parser()._actions for o in a.option_strings} - set(SHARED_FLAGS)
    return "," in algo or "," in env or any(t.split("=")[0] in own for t in argv)


def _names(flag: str, text: str, example: str) -> list[str]:
    """The names of a comma-separated flag; an empty one (a trailing or doubled comma) is refused."""
    names = [t.strip() for t in text.split(",")]
    if text and not all(names):
        raise UsageError(f"{flag}: {text!r} holds an empty name (a trailing or doubled comma); "
                         f"give the names with single commas between them, e.g. {flag} {example}")
    return [t for t in names if t]


def _given(argv: Sequence[str]) -> list[str]:
    """The flags on the command line, each once, in order (``--flag=value`` counts as ``--flag``)."""
    return list(dict.fromkeys(t.split("=")[0] for t in argv if t.startswith("--")))


def _check_tasks(tasks: Sequence[str], entry: str) -> None:
    """Every --env name must be a task run.py knows (a registered one or a gymnasium id), before any
    run starts; a stand-in --entry (the tests' fake run.py) has tasks of its own."""
    if Path(entry).resolve() != RUN_PY.resolve():
        return
    from predicates.registry import TaskError
    for t in tasks:
        try:
            _registry().get_task(t)
        except TaskError as exc:
            raise UsageError(str(exc)) from None

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="run.py (grid)", allow_abbrev=False, description="Grids of runs, the paper's protocol, the report. "
                                "Any other flag (e.g. --total-steps) is passed to every run.")
    p.add_argument("--algo", default="", help="comma-separated algorithms")
    p.add_argument("--env", default="", help="comma-separated tasks")
    p.add_argument("--seeds", default="", help="'paper' (the ten seeds of Sec. V-C) or e.g. 0,7,13 (default: 0)")
    p.add_argument("--protocol", default="", choices=("",) + PROTOCOLS,
                   help="paper: the 10 tasks x pairs x 10 seeds at the paper's budgets; small: the reduced-budget "
                        "replication of README 'Results' (10 seeds, CPU-sized budgets); powered: three of its pairs "
                        "with the seeds of results/powered/PLAN.md; paper-tasks: DoorKey-8x8, Pong-RAM and "
                        "LunarLanderContinuous at the paper's budgets; quick: minutes on a laptop")
    p.add_argument("--columns", default="all", choices=["all", "pairs"],
                   help="with --protocol: 'pairs' runs only each task's (base, H-variant) pairs, the extra columns later")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="runs at a time (default: the cores)")
    p.add_argument("--backend", default="local", choices=["local", "ray"],
                   help="local (a pool of --workers processes) or ray (one Ray task per run)")
    p.add_argument("--ray-address", default=None, help="address of a running Ray cluster (default: start a local one)")
    p.add_argument("--out", default="runs", help="root of the run folders")
    p.add_argument("--ablation", default="", help="comma-separated: " + ", ".join(ABLATIONS))
    p.add_argument("--tune", action="store_true", help="Sec. IV-I tuning on held-out seeds 1 and 2 (writes tuning.json)")
    p.add_argument("--tune-base", default="", metavar="FLAG=v1,v2;FLAG=v1,v2",
                   help="with --tune: the baselines' own knobs, tuned with the same seeds and budget")
    p.add_argument("--report", default="", metavar="RUNS_DIR", help="write the tables and figures for RUNS_DIR")
    p.add_argument("--report-out", default="", help="where the report goes (default: RUNS_DIR/report; --out works too)")
    p.add_argument("--report-family", default="paper", choices=["paper", "full"],
                   help="Holm's primary family: one primary pair per task (paper, Sec. VI) or every pair (full)")
    p.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    p.add_argument("--hours", type=float, default=0.0,
                   help="start only the runs whose estimated CPU time (the dry run's) ends within this many "
                        "hours of the grid's start, e.g. a batch job's time limit; the rest wait for the next "
                        "grid (default: no limit)")
    p.add_argument("--entry", default=str(RUN_PY), help=argparse.SUPPRESS)   # tests: a fake run.py
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ns, rest = _parser().parse_known_args(argv)
    passthrough = tuple(rest)
    for bad in ("--seed", "--tag", "--quiet", "--algo", "--env"):
        if any(t == bad or t.startswith(bad + "=") for t in passthrough):
            raise UsageError(f"{bad}: set by the grid for every run; use --seeds / --ablation instead")

    if ns.report:
        from protocol import report
        stray = [f for f in _given(argv) if f not in REPORT_FLAGS]
        if stray:
            raise UsageError(f"--report: {', '.join(stray)} {'does' if len(stray) == 1 else 'do'} not apply to the "
                             "report, which reads every finished run under RUNS_DIR; leave "
                             f"{'it' if len(stray) == 1 else 'them'} out (run the grid first, then the report)")
        # the issue spells it --report RUNS_DIR --out DIR; --report-out says the same
        explicit_out = any(t == "--out" or t.startswith("--out=") for t in argv)
        return report.main(ns.report, ns.report_out or (ns.out if explicit_out else None), family=ns.report_family)

    if ns.workers < 1:
        raise UsageError(f"--workers: must be >= 1, got {ns.workers}")
    cores = os.cpu_count() or 1
    if ns.backend == "local" and ns.workers > MAX_WORKERS_PER_CORE * cores:
        raise UsageError(f"--workers: at most {MAX_WORKERS_PER_CORE * cores} runs at a time on this machine "
                         f"({MAX_WORKERS_PER_CORE} x its {cores} cores; each run is a process), got {ns.workers}; "
                         "give fewer, or --backend ray for a cluster")
    if not (math.isfinite(ns.hours) and ns.hours >= 0):
        raise UsageError(f"--hours: expected a number of hours > 0 (0: no limit), got {ns.hours:g}")
    if ns.backend == "ray" and not ns.dry_run:
        try:                                  # before any folder is made, not once the grid has started
            import ray  # noqa: F401
        except ImportError:
            raise UsageError(f"--backend ray: the 'ray' package is missing; pip install {RAY_PIN}") from None
    seeds = parse_seeds(ns.seeds) if ns.seeds else None
    algos = _names("--algo", ns.algo, "ppo,h-ppo")
    tasks = _names("--env", ns.env, "CartPole-v1,MiniGrid-DoorKey-5x5")
    check_algorithms(algos)
    ablations = _names("--ablation", ns.ablation, "hp-only,hr-only")
    for ab in ablations:
        ablation_variants("h-x", ab)             # validates the name
    _check_tasks(tasks, ns.entry)
    notes: list[str] = []
    if ns.tune:
        h_algos = [a for a in algos if a.startswith("h-")]
        if not h_algos or not tasks:
            raise UsageError("--tune: give the H-variants and tasks to tune, e.g. --algo h-ppo --env CartPole-v1")
        for n in notes:
            print(n)
        if ns.dry_run:       # the H-variants' beta0 x lambda grid on the held-out seeds
            for h_algo in h_algos:
                for task in tasks:
                    for j in tune_jobs(h_algo, task, passthrough):
                        print(" ".join(j.command((Path(ns.out) / "tune").resolve(), ns.entry)))
            return 0
        return run_tuning(h_algos, tasks, passthrough, Path(ns.out) / "tune", ns.workers, ns.backend,
                          ns.ray_address, Path(ns.entry), argv, base_knobs=parse_knobs(ns.tune_base))
    if ns.protocol:
        jobs, notes = protocol_jobs(ns.protocol, seeds, passthrough, algos, tasks, columns=ns.columns)
        if ablations:
            jobs = _dedupe(jobs + [Job(j.algo, j.task, j.seed, tag, j.flags + extra) for j in jobs
                                   for ab in ablations for tag, extra in ablation_variants(j.algo, ab)])
    else:
        if not algos or not tasks:
            raise UsageError("a grid needs --algo a,b and --env t1[,t2] (or --protocol " + "|".join(PROTOCOLS) + ")")
        jobs = expand(algos, tasks, seeds or (0,), passthrough, ablations)
    jobs, more = drop_unavailable(jobs)
    notes += more
    for n in notes:
        print("note: " + n)
    if not jobs:
        raise UsageError("the grid is empty after leaving out unavailable combinations")
    if ns.dry_run:                                   # the commands, each with its estimated CPU cost
        from protocol import cost
        registry, known = _registry(), {}
        for t in dict.fromkeys(j.task for j in jobs):
            try:                                     # a gymnasium id too, not only the registered tasks
                known[t] = registry.get_task(t)
            except Exception:                        # a stand-in --entry's own task: not priced
                pass
        for line in cost.dry_run_lines(jobs, known, ns.out, ns.entry, lambda j: done_status(j, ns.out)[0]):
            print(line)
        return 0
    info = {"protocol": ns.protocol or "custom", "seeds": sorted({j.seed for j in jobs}),
            "ablations": ablations, "passthrough": list(passthrough), "notes": notes}
    outcomes = run_grid(jobs, ns.out, ns.workers, ns.backend, ns.ray_address, ns.entry, argv,
                        {**info, "hours": ns.hours}, hours=ns.hours)
    return 1 if any(o.status == "failed" for o in outcomes) else 0
