"""Grids of runs: several algorithms x tasks x seeds in one call, the paper's protocol, the tuning
protocol of Sec. IV-I / Table 1 and the ablations of Sec. IV-G and Sec. VIII-A.

    python run.py --algo ppo,h-ppo --env MiniGrid-DoorKey-5x5 --seeds 0,7,13 --total-steps 50000
    python run.py --protocol paper                         # 10 tasks x pairs x 10 seeds, paper budgets
    python run.py --protocol quick --workers 2             # minutes on a laptop
    python run.py --algo ppo,h-ppo --env CartPole-v1 --ablation beta-grid,lambda-grid
    python run.py --algo h-ppo --env CartPole-v1 --tune --total-steps 20000 --tune-base "ent-coef=0,0.01"
    python run.py --report runs --report-out report

Every run is its own process, ``python run.py --algo A --env T --seed S --out OUT [--tag X]
[flags] --quiet``, started by a pool of ``--workers`` threads (local backend) or as a Ray task
with one CPU (``--backend ray``; one GPU too when the flags say ``--device cuda``).  ``protocol``
imports no algorithm: the runs reach them through run.py.

Resuming: a run whose ``summary.json`` exists and whose ``config.json`` holds the same values for
every flag the grid passes (algo, env, seed, tag and the pass-through flags) is skipped; a folder
without ``summary.json`` (killed, crashed) is run again: run.py continues it from its checkpoint
if it left one (runkeeper/keeper.py), otherwise from scratch; a run whose configuration differs
from the grid's, or whose summary.json says it failed (or cannot be read), is run again with
``--fresh``.  The runs write their output to files, not to pipes: a grid that dies leaves its runs
going (they finish; the next grid skips them, or is refused by a folder's lock while one still
runs); SIGTERM or SIGHUP to the grid stops each running run with a checkpoint, and the same command
continues them.
Jobs that map to the same folder are run once.  A crashing run is reported with the tail of its
stderr and the others go on; the exit status is 1 if any run failed.

Each grid writes ``<out>/manifest.json`` (and a timestamped copy under ``<out>/_grid/``): the exact
command, versions, git commit, machine, seeds, and every job with its outcome; the stdout/stderr of
each run is kept in ``<out>/_grid/logs/``.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as _dt
import itertools
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from hp_hr.variants import SECONDARY, VARIANTS, base_of
from runkeeper.cli import ALIASES, MAX_SEED, UsageError
from runkeeper.files import write_json_atomic
from runkeeper.runlog import git_commit, run_dir, versions
from runkeeper.seeding import PAPER_SEEDS

REPO = Path(__file__).resolve().parents[1]
RUN_PY = REPO / "run.py"
RAY_PIN = "ray==2.61.0"

# Sec. IV-I / Table 1: the pre-registered search grid, on two seeds that are not among the ten
TUNE_SEEDS = (1, 2)
STRENGTH_GRID = (0.25, 0.5, 0.75, 1.0)
ALPHA_SPLITS = ("0.25,0.75", "0.75,0.25")        # only for tasks with J = 2 predicates
COMPONENTS = ("sama", "dana", "bheda", "danda")
STRESS_FRAC = 0.25

# --protocol quick: small budgets that finish in minutes on two cores (not the paper's numbers)
QUICK_SEEDS = (0, 7, 13)
QUICK_TASKS = {
    "CartPole-v1": {"pairs": (("ppo", "h-ppo"),), "flags": ("--total-steps", "20000", "--eval-every", "2000",
                                                            "--eval-episodes", "5")},
    "MiniGrid-DoorKey-5x5": {"pairs": (("ppo", "h-ppo"),), "flags": ("--total-steps", "50000", "--eval-every",
                                                                     "5000", "--eval-episodes", "5")},
}

# --protocol small: the reduced-budget replication that fits a CPU (README, "Results"): the paper's
# ten seeds, evaluations every 5% of the budget; "also" are the extra columns (pbrs-ppo = HR only,
# rnd-ppo) and "hp_only" the H-variants also run with --lam 0 (HP only, tag hp-only); "budgets"
# gives a pair whose base has no plateau by the task's budget a longer one (base algorithm -> steps)
SMALL_TASKS = {
    # A2C: at 150k steps all of its first six seeds evaluated 0 throughout, policy entropy at ln 7
    # (uniform); one seed run to 600k (results/diagnosis/doorkey-a2c-budget) first scored at 540k
    # and reached 0.96 at 570k. So its pair gets 1M steps, a margin for slower seeds.
    "MiniGrid-DoorKey-5x5": {"budget": 150_000, "episodes": 20, "pairs": (("ppo", "h-ppo"), ("a2c", "h-a2c")),
                             "also": ("pbrs-ppo",), "hp_only": ("h-ppo",), "budgets": {"a2c": 1_000_000}},
    # Sokoban: at 300k steps PPO, A2C and H-PPO (seed 0 each, results/diagnosis/sokoban-300k) never
    # left the no-box return of -6 in greedy evaluation. PPO run to 2M (results/diagnosis/
    # sokoban-budget) first rose at 350k and levelled off after ~1.35M, so the task gets 2M steps.
    # A2C and H-A2C run to 2M (same folder) stayed at -6: a base that never learns gives the steps
    # endpoint no plateau to measure from, and the prior did not make A2C learn either, so the A2C
    # pair is left out here (README "Results" says so).
    "Sokoban-7x7": {"budget": 2_000_000, "episodes": 20, "pairs": (("ppo", "h-ppo"),),
                    "also": ("pbrs-ppo",), "hp_only": ("h-ppo",)},
    "LunarLander-v2": {"budget": 500_000, "episodes": 10, "pairs": (("ppo", "h-ppo"),),
                       "also": ("pbrs-ppo", "rnd-ppo"), "hp_only": ()},
    "CartPole-v1": {"budget": 50_000, "episodes": 10, "pairs": (("dqn", "h-dqn"),), "also": (), "hp_only": ("h-dqn",)},
    "Pendulum-v1": {"budget": 20_000, "episodes": 10, "pairs": (("sac", "h-sac"),), "also": (), "hp_only": ()},
}


# --protocol powered: the small study's three cheapest pairs at the seed counts that give a Welch test
# at Holm's first step (0.05 / 3) 80% power against the paper's 29.4% cut in steps-to-80%
# (results/powered/PLAN.md, computed by results/powered/plan.py from the small study's spreads and
# held equal to it by tests/test_powered.py). Seeds 1000, 1001, ...: none of the paper's ten. The
# runs take the small study's flags (its budgets, evaluations and code); the pairs run in this order.
POWERED_SEED_START = 1000
POWERED_TASKS = {"CartPole-v1": (("dqn", "h-dqn"), 45), "MiniGrid-DoorKey-5x5": (("ppo", "h-ppo"), 17),
                 "LunarLander-v2": (("ppo", "h-ppo"), 18)}

# --protocol paper-tasks: the paper's own tasks for three pairs at the paper's budgets and early
# stopping (Sec. V-D), the paper's seeds in their order (the first seed of a pair is its base alone
# when the grid is asked for one seed): task -> (pair, seeds per method)
PAPER_TASKS = {"MiniGrid-DoorKey-8x8": (("a2c", "h-a2c"), 10), "Pong-RAM": (("dqn", "h-dqn"), 5),
               "LunarLanderContinuous-v2": (("sac", "h-sac"), 5)}


def small_flags(task: str, algo: str = "") -> tuple[str, ...]:
    """The flags of ``algo``'s runs on ``task`` in --protocol small (its pair's budget)."""
    spec = SMALL_TASKS[task]
    budget = spec.get("budgets", {}).get(base_of(algo), spec["budget"]) if algo else spec["budget"]
    return ("--no-early-stop", "--total-steps", str(budget), "--eval-every", str(budget // 20),
            "--eval-episodes", str(spec["episodes"]))


# --------------------------------------------------------------------------------------------
# Jobs
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Job:
    """One run of the grid: ``run.py --algo algo --env task --seed seed [--tag tag] flags``."""

    algo: str
    task: str
    seed: int
    tag: str = ""
    flags: tuple[str, ...] = ()

    @property
    def method(self) -> str:
        return self.algo + (f"+{self.tag}" if self.tag else "")

    def folder(self, out: str | Path) -> Path:
        return run_dir(out, self.task, self.algo, self.seed, self.tag)

    def command(self, out: str | Path, entry: str | Path = RUN_PY) -> list[str]:
        cmd = [sys.executable, str(entry), "--algo", self.algo, "--env", self.task, "--seed", str(self.seed),
               "--out", str(out)]
        if self.tag:
            cmd += ["--tag", self.tag]
        return cmd + ["--fast-prior"] + list(self.flags) + ["--quiet"]      # the prior's compiled path: same bits

    def label(self) -> str:
        return f"{self.method} {self.task} seed {self.seed}"


def parse_seeds(text: str) -> tuple[int, ...]:
    if text == "paper":
        return tuple(PAPER_SEEDS)
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise UsageError(f"--seeds: expected 'paper' or comma-separated integers, got {text!r}") from None
    if not seeds:
        raise UsageError("--seeds: no seeds given; use 'paper' or e.g. 0,7,13")
    if any(s < 0 or s > MAX_SEED for s in seeds):
        raise UsageError(f"--seeds: every seed must be between 0 and {MAX_SEED}, got {text!r}")
    return seeds


def check_algorithms(algos: Sequence[str]) -> None:
    """Every name in --algo must be an algorithm: a misspelt one is an error, not a silent drop."""
    import difflib
    for a in algos:
        if a not in VARIANTS:
            close = difflib.get_close_matches(a, list(VARIANTS), n=1)
            raise UsageError(f"--algo: unknown algorithm {a!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
                             + f"; choose from {', '.join(VARIANTS)}")


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _dedupe(jobs: Iterable[Job]) -> list[Job]:
    """One job per run folder, first occurrence wins."""
    seen, out = set(), []
    for j in jobs:
        key = (j.task, j.method, j.seed)
        if key not in seen:
            seen.add(key)
            out.append(j)
    return out


def _registry():
    """The task registry lives with the predicates (docs/design.md §1); imported only when a protocol or
    an availability check needs it, so that hp_hr itself depends on nothing of the project."""
    from predicates import registry
    return registry


def ablation_variants(algo: str, ablation: str) -> list[tuple[str, tuple[str, ...]]]:
    """(tag, flags) of one ablation of an H-variant (Sec. IV-G, Sec. VIII-A)."""
    if not algo.startswith("h-"):
        return []
    g = lambda v: f"{v:g}"  # noqa: E731
    table = {
        "hp-only": [("hp-only", ("--lam", "0"))],
        "hr-only": [("hr-only", ("--beta0", "0"))],
        "none": [("none", ("--beta0", "0", "--lam", "0"))],
        "beta-grid": [(f"beta{g(b)}", ("--beta0", g(b))) for b in STRENGTH_GRID],
        "lambda-grid": [(f"lam{g(v)}", ("--lam", g(v))) for v in STRENGTH_GRID],
        "drops": [(f"drop-{c}", ("--drop", c)) for c in COMPONENTS],
        "stress": [(f"corrupt{round(100 * STRESS_FRAC)}", ("--corrupt", g(STRESS_FRAC)))],
    }
    if ablation not in table:
        raise UsageError(f"--ablation: unknown ablation {ablation!r}; choose from {', '.join(table)}")
    return table[ablation]


ABLATIONS = ("hp-only", "hr-only", "none", "beta-grid", "lambda-grid", "drops", "stress")


def expand(algos: Sequence[str], tasks: Sequence[str], seeds: Sequence[int], flags: Sequence[str] = (),
           ablations: Sequence[str] = ()) -> list[Job]:
    """algos x tasks x seeds, plus each ablation of every H-variant among ``algos``."""
    jobs = []
    for task, algo, seed in itertools.product(tasks, algos, seeds):
        jobs.append(Job(algo, task, seed, "", tuple(flags)))
        for ab in ablations:
            for tag, extra in ablation_variants(algo, ab):
                jobs.append(Job(algo, task, seed, tag, tuple(flags) + extra))
    return _dedupe(jobs)


PROTOCOLS = ("paper", "small", "powered", "paper-tasks", "quick")


def protocol_jobs(name: str, seeds: Sequence[int] | None, flags: Sequence[str], algos: Sequence[str] = (),
                  tasks: Sequence[str] = (), registry=None, columns: str = "all") -> tuple[list[Job], list[str]]:
    """The jobs of ``--protocol NAME`` (one of PROTOCOLS; optionally restricted by --algo / --env) and notes.

    ``columns="pairs"`` keeps only each task's (base, H-variant) pairs: the extra columns of
    ``--protocol small`` (HR only, HP only, RND) and the paper's secondary baselines are left out,
    so that a grid that cannot finish at once runs the pairs first."""
    registry = registry or _registry()
    known = registry.all_tasks()
    notes = []
    per_task: dict[str, tuple[int, ...]] = {}     # powered, paper-tasks: each task's own seeds unless --seeds
    if name == "paper":
        plan = {t: (known[t].paper_pairs, ("--early-stop",)) for t in registry.paper_task_names()}
        seeds = seeds or PAPER_SEEDS
    elif name == "quick":
        plan = {}
        for t, spec in QUICK_TASKS.items():
            if t in known:
                plan[t] = (spec["pairs"], ("--no-early-stop",) + spec["flags"])
            else:
                notes.append(f"--protocol quick: {t} is not registered yet; left out")
        seeds = seeds or QUICK_SEEDS
    elif name == "small":
        plan = {t: (spec["pairs"], small_flags(t)) for t, spec in SMALL_TASKS.items()}
        seeds = seeds or PAPER_SEEDS
    elif name == "powered":
        plan = {t: ((pair,), small_flags(t, pair[0])) for t, (pair, _) in POWERED_TASKS.items()}
        per_task = {t: tuple(range(POWERED_SEED_START, POWERED_SEED_START + n)) for t, (_, n) in POWERED_TASKS.items()}
    elif name == "paper-tasks":
        plan = {t: ((pair,), ("--early-stop",)) for t, (pair, _) in PAPER_TASKS.items()}
        per_task = {t: PAPER_SEEDS[:n] for t, (_, n) in PAPER_TASKS.items()}
    else:
        raise UsageError(f"--protocol: expected one of {', '.join(PROTOCOLS)}, got {name!r}")
    jobs = []
    for task, (pairs, pflags) in plan.items():
        if tasks and task not in tasks:
            continue
        methods = [m for pair in pairs for m in pair]
        if name == "paper" and columns == "all" and any(base == "ppo" for base, _ in pairs):
            methods += [m for m in SECONDARY if m in known[task].algos]
        variants = [(m, "", ()) for m in methods]
        if name == "small" and columns == "all":
            variants += [(m, "", ()) for m in SMALL_TASKS[task]["also"]]
            variants += [(m, "hp-only", ("--lam", "0")) for m in SMALL_TASKS[task]["hp_only"]]
        task_jobs = []
        for algo, tag, extra in dict.fromkeys(variants):
            if algos and algo not in algos:
                continue
            own = small_flags(task, algo) if name in ("small", "powered") else pflags
            for seed in (seeds or per_task[task]):
                task_jobs.append(Job(algo, task, seed, tag, tuple(own) + tuple(flags) + extra))
        if per_task:         # seed by seed, so that a grid stopped part-way leaves both arms the same size
            task_jobs.sort(key=lambda j: (seeds or per_task[task]).index(j.seed))
        jobs += task_jobs
    if not jobs:
        raise UsageError(f"--protocol {name}: no run left after the --algo/--env filters")
    return _dedupe(jobs), notes


def drop_unavailable(jobs: list[Job]) -> tuple[list[Job], list[str]]:
    """Leave out algo/task combinations the registry says cannot run (e.g. dqn on Pendulum)."""
    try:
        registry = _registry()
    except ImportError:
        return jobs, []
    keep, notes, cache = [], [], {}
    for j in jobs:
        if j.task not in cache:
            try:
                cache[j.task] = registry.get_task(j.task).algos
            except Exception:               # unknown task: let the run report it
                cache[j.task] = None
        algos = cache[j.task]
        if algos is not None and j.algo not in algos:
            note = f"{j.algo} is not available on {j.task} (it offers {', '.join(algos)}); left out"
            if note not in notes:
                notes.append(note)
            continue
        keep.append(j)
    return keep, notes


# --------------------------------------------------------------------------------------------
# Resuming: does a finished run with the same configuration exist?
# --------------------------------------------------------------------------------------------

def flag_values(flags: Sequence[str]) -> dict[str, Any]:
    """``["--total-steps", "100", "--no-early-stop"]`` -> ``{"total_steps": "100", "early_stop": False}``."""
    out: dict[str, Any] = {}
    i = 0
    flags = list(flags)
    while i < len(flags):
        tok = flags[i]
        if not tok.startswith("--"):
            i += 1
            continue
        name, eq, val = tok[2:].partition("=")
        key = name.replace("-", "_")
        key = ALIASES.get(key, key)                  # an old name (SAC's --lr) counts as the new one
        if eq:
            out[key] = val
        elif i + 1 < len(flags) and not flags[i + 1].startswith("--"):
            out[key] = flags[i + 1]
            i += 1
        elif key.startswith("no_"):
            out[key[3:]] = False
        else:
            out[key] = True
        i += 1
    return out


def _same(want: Any, have: Any) -> bool:
    if isinstance(want, bool) or isinstance(have, bool):
        return bool(want) == bool(have) and isinstance(have, bool) == isinstance(want, bool)
    try:
        return math.isclose(float(want), float(have), rel_tol=1e-12, abs_tol=0.0)
    except (TypeError, ValueError):
        return str(want) == str(have)


def _config_diff(job: Job, folder: Path) -> list[str] | None:
    """The job's values that the folder's config.json does not hold ("key=old->new"); None when
    there is no readable config.json."""
    try:
        args = json.loads((folder / "config.json").read_text())["args"]
        args = {ALIASES.get(k, k): v for k, v in args.items()}        # a config from before a rename
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    want = {"algo": job.algo, "env": job.task, "seed": job.seed, "tag": job.tag,
            **{k: v for k, v in flag_values(job.flags).items() if k not in ("quiet", "out", "fresh", "resume", "fast_prior")}}
    return [f"{k}={args.get(k, '?')}->{want[k]}" for k, v in want.items() if k not in args or not _same(v, args[k])]


def done_status(job: Job, out: str | Path) -> tuple[bool, str]:
    """(True, "") if the run's folder holds a summary.json and a config with the job's values.
    An unfinished run whose config differs is "config changed" too: run.py would refuse to continue
    its checkpoint with other settings, so the grid must start it over."""
    folder = job.folder(out)
    if not (folder / "summary.json").exists():
        if not folder.exists():
            return False, "new"
        diff = _config_diff(job, folder)
        return (False, "config changed (unfinished): " + ", ".join(diff)) if diff else (False, "no summary.json")
    try:
        summary = json.loads((folder / "summary.json").read_text())
        status, reason = summary.get("status", "finished"), summary.get("reason", "")
    except (OSError, ValueError, AttributeError):
        return False, "unreadable summary.json"
    if status != "finished":
        return False, f"failed earlier ({reason or status})"
    diff = _config_diff(job, folder)
    if diff is None:
        return False, "unreadable config.json"
    if diff:
        return False, "config changed: " + ", ".join(diff)
    return True, ""


# --------------------------------------------------------------------------------------------
# Executing
# --------------------------------------------------------------------------------------------

@dataclass
class Outcome:
    job: Job
    status: str              # finished | skipped | failed | deferred (--hours: left for the next grid)
    rc: int | None = None
    wall_s: float = 0.0
    error: str = ""
    log: str = ""


def _tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


#: the runs this grid process has started and not yet seen end (a signal to the grid reaches them)
_RUNNING: set[subprocess.Popen] = set()
_RUNNING_LOCK = threading.Lock()
#: set (under the lock) when the grid is being stopped: no run starts after that
_STOPPING = threading.Event()
STOPPED_RC = -1                           # execute_command's return code for a run it did not start


def execute_command(cmd: list[str], cwd: str, env: dict[str, str] | None = None) -> tuple[int, str, str, float]:
    """Run one command; (returncode, stdout, stderr, seconds).  Also the body of the Ray task.
    The run writes its output to files, not to a pipe: if the grid dies, the run is not killed by
    a broken pipe at its next print but finishes (or is stopped by the signal the grid passes on)."""
    import tempfile
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        with _RUNNING_LOCK:               # checked and started under the lock the stopping grid takes
            if _STOPPING.is_set():
                return STOPPED_RC, "", "not started: the grid was stopped", 0.0
            proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
            _RUNNING.add(proc)
        try:
            rc = proc.wait()
        finally:
            with _RUNNING_LOCK:
                _RUNNING.discard(proc)
        out.seek(0)
        err.seek(0)
        return rc, out.read(), err.read(), time.perf_counter() - t0


def _pass_signal_on(signum: int, frame: Any) -> None:
    """SIGTERM/SIGHUP to the grid: each running run gets SIGTERM, checkpoints and stops unfinished
    (the same grid command continues it); then the grid ends with 128 + signum."""
    with _RUNNING_LOCK:
        _STOPPING.set()                   # a worker thread must not start the next queued run now
        procs = list(_RUNNING)
    for proc in procs:
        try:
            proc.send_signal(signal.SIGTERM)
        except OSError:
            pass
    for proc in procs:
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
    print(f"grid: {signal.Signals(signum).name}: {len(procs)} running run(s) stopped with a checkpoint; "
          "the same command continues them", file=sys.stderr)
    os._exit(128 + signum)


def _log_path(out: Path, job: Job) -> Path:
    d = out / "_grid" / "logs"
    d.mkdir(parents=True, exist_ok=True)
    return d / f"{job.task.replace('/', '_')}__{job.method}__seed{job.seed}.log"


def _record(out: Path, job: Job, rc: int, stdout: str, stderr: str, wall: float) -> Outcome:
    log = _log_path(out, job)
    log.write_text(f"$ {' '.join(job.command(out))}\n--- stdout\n{stdout}\n--- stderr\n{stderr}")
    finished = (job.folder(out) / "summary.json").exists()
    if rc == 0 and finished:
        return Outcome(job, "finished", rc, wall, log=str(log))
    why = _tail(stderr) or _tail(stdout) or ("no summary.json written" if rc == 0 else f"exit status {rc}")
    return Outcome(job, "failed", rc, wall, error=why, log=str(log))


def _uses_gpu(job: Job) -> bool:
    return str(flag_values(job.flags).get("device", "cpu")).startswith("cuda")


class TimeLimit:
    """``--hours H``: a run starts only if its estimated CPU time ends within H hours of the grid's
    start, so that a batch job's time limit (or a machine's) does not cut runs off halfway; the runs
    left over are "deferred" and the same command starts them later.  One run per core makes a
    run's wall-clock about its CPU time.  A run is priced when a worker is about to start it, as
    the dry run prices it (protocol/cost.py: its method's finished runs, speeds.json, the share a
    checkpointed run has left), so each finished run sharpens the estimate of the next; a run that
    nothing prices starts.  Holds only plain data, so that Ray can send it to its workers."""

    def __init__(self, hours: float, out: str | Path, clock=time.time):
        self.ends_at = clock() + hours * 3600.0
        self.out, self.clock = Path(out), clock

    def cost_s(self, job: Job) -> float:
        """CPU seconds the job still needs; the finished runs of its method in ``out`` give the rate."""
        from protocol import cost
        try:
            tasks = {job.task: _registry().get_task(job.task)}
        except Exception:                     # unknown task: nothing prices it
            return math.nan
        _, priced = cost.price([job], tasks, self.out, lambda j: done_status(j, self.out)[0])
        return priced.get(job, (math.nan, ""))[0]

    def fits(self, job: Job) -> bool:
        c = self.cost_s(job)
        return not math.isfinite(c) or self.clock() + c <= self.ends_at


DEFERRED = "deferred"                     # _unless_done's answer for a run --hours leaves for later


def _unless_done(job: Job, out: Path, entry: Path, env: dict[str, str], limit: TimeLimit | None = None):
    """Run the job, unless its run has been finished since the grid planned it (by another grid
    or a hand-started run into the same folder): then None, and the job counts as skipped; or
    unless it would not end within ``limit``: then DEFERRED."""
    if done_status(job, out)[0]:
        return None
    if limit is not None and not limit.fits(job):
        return DEFERRED
    return execute_command(job.command(out, entry), str(REPO), env)


def _outcome(out: Path, job: Job, got) -> Outcome:
    if got is None:
        return Outcome(job, "skipped")
    if isinstance(got, str):                  # DEFERRED (a copy of it, from a Ray worker)
        return Outcome(job, "deferred", error="would not end within --hours")
    return _record(out, job, *got)


def run_local(jobs: Sequence[Job], out: Path, workers: int, entry: Path, report=print,
              limit: TimeLimit | None = None) -> list[Outcome]:
    outcomes: list[Outcome] = []
    env = _child_env()
    with cf.ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futs = {pool.submit(_unless_done, j, out, entry, env, limit): j for j in jobs}
        for k, fut in enumerate(cf.as_completed(futs), 1):
            job = futs[fut]
            try:
                o = _outcome(out, job, fut.result())
            except Exception as exc:          # could not even start the process
                o = Outcome(job, "failed", None, 0.0, error=repr(exc))
            outcomes.append(o)
            report(_progress_line(k, len(jobs), o))
    return outcomes


def run_ray(jobs: Sequence[Job], out: Path, workers: int, entry: Path, address: str | None,
            report=print, limit: TimeLimit | None = None) -> list[Outcome]:
    """Each run is a Ray task with one CPU (and one GPU with --device cuda).  On a multi-node cluster
    the repository must sit at the same path on every node and --out on a shared filesystem."""
    try:
        import ray
    except ImportError:
        raise UsageError(f"--backend ray: the 'ray' package is missing; pip install {RAY_PIN}") from None
    if not ray.is_initialized():
        # the task function lives in this module: Ray's workers must be able to import hp_hr
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    task = ray.remote(_unless_done)           # on the worker: skipped if finished meanwhile, else run
    env = _child_env()
    refs = {}
    for j in jobs:
        ref = task.options(num_cpus=1, num_gpus=1 if _uses_gpu(j) else 0).remote(j, out, entry, env, limit)
        refs[ref] = j
    outcomes: list[Outcome] = []
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        job = refs[ready[0]]
        try:
            o = _outcome(out, job, ray.get(ready[0]))
        except Exception as exc:              # the task itself died (node lost, ...)
            o = Outcome(job, "failed", None, 0.0, error=repr(exc))
        outcomes.append(o)
        report(_progress_line(len(outcomes), len(jobs), o))
    return outcomes


def _progress_line(k: int, n: int, o: Outcome) -> str:
    head = f"[{k}/{n}] {o.status:<8} {o.job.label()} ({o.wall_s:.1f} s)"
    if o.status == "failed":
        head += "\n    " + o.error.replace("\n", "\n    ") + f"\n    full log: {o.log}"
    return head


class GpuSampler:
    """Where ``nvidia-smi`` exists, sample GPU utilisation every 60 s (Sec. IV-H) into
    ``<out>/_grid/gpu_samples.csv`` and integrate GPU-hours (busy GPUs x interval)."""

    def __init__(self, out: Path, interval: float = 60.0):
        self.exe = shutil.which("nvidia-smi")
        self.path = out / "_grid" / "gpu_samples.csv"
        self.interval = interval
        self.gpu_hours = 0.0
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        if self.exe:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()
        return self

    def _loop(self):
        with open(self.path, "a") as fh:
            while not self._stop.wait(self.interval):
                try:
                    res = subprocess.run([self.exe, "--query-gpu=index,utilization.gpu,memory.used",
                                          "--format=csv,noheader,nounits"], capture_output=True, text=True, timeout=20)
                except (OSError, subprocess.SubprocessError):
                    continue
                now = time.time()
                for line in res.stdout.strip().splitlines():
                    fh.write(f"{now:.0f},{line.replace(' ', '')}\n")
                    try:
                        if float(line.split(",")[1]) > 0:
                            self.gpu_hours += self.interval / 3600
                    except (IndexError, ValueError):
                        pass
                fh.flush()

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=5)

    def summary(self) -> dict:
        if not self.exe:
            return {"gpu": "no GPU (nvidia-smi not found): GPU-hours not measured"}
        return {"gpu": "sampled with nvidia-smi every 60 s", "gpu_hours": round(self.gpu_hours, 4),
                "samples": str(self.path)}


def _manifest(out: Path, argv: Sequence[str], info: dict, outcomes: Sequence[Outcome], started: str) -> dict:
    return {"command": [sys.executable, str(RUN_PY)] + list(argv), "started": started,
            "ended": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "versions": versions(), "git_commit": git_commit(),
            "machine": {"node": platform.node(), "platform": platform.platform(), "cpus": os.cpu_count()},
            **info,
            "counts": {s: sum(o.status == s for o in outcomes) for s in ("finished", "skipped", "failed", "deferred")},
            "runs": [{**asdict(o.job), "folder": str(o.job.folder(out)), "status": o.status, "rc": o.rc,
                      "wall_s": round(o.wall_s, 3), "error": o.error, "log": o.log} for o in outcomes]}


def run_grid(jobs: Sequence[Job], out: str | Path, workers: int = 1, backend: str = "local",
             ray_address: str | None = None, entry: str | Path = RUN_PY, argv: Sequence[str] = (),
             info: dict | None = None, report=print, hours: float = 0.0) -> list[Outcome]:
    """Skip finished runs, execute the rest (with ``hours``, only those that end within them:
    TimeLimit), write the manifest; returns every job's outcome."""
    out = Path(out).resolve()          # the runs start in the repository root, not in the caller's folder
    out.mkdir(parents=True, exist_ok=True)
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    todo, outcomes = [], []
    for j in _dedupe(jobs):
        done, why = done_status(j, out)
        if done:
            outcomes.append(Outcome(j, "skipped"))
        elif why.startswith(("config changed", "unreadable", "failed earlier")):
            # start over: a checkpoint left there belongs to the old configuration or to a run that
            # failed (run.py refuses a folder that holds a finished or failed run unless --fresh)
            report(f"re-running {j.label()} from scratch: {why}")
            todo.append(Job(j.algo, j.task, j.seed, j.tag, j.flags + ("--fresh",)))
        else:
            # killed or crashed: run.py continues from the folder's checkpoint if there is one
            todo.append(j)
    limit = TimeLimit(hours, out) if hours else None
    report(f"grid: {len(outcomes) + len(todo)} runs, {len(outcomes)} already finished, {len(todo)} to run "
           f"({backend}, {workers} worker{'s' * (workers != 1)}) -> {out}"
           + (f"; only runs that end within {hours:g} h start" if limit else ""))
    passing_on = backend == "local" and threading.current_thread() is threading.main_thread()
    before = {signum: signal.signal(signum, _pass_signal_on) for signum in (signal.SIGTERM, signal.SIGHUP)} \
        if passing_on else {}
    try:
        with GpuSampler(out) as gpu:
            if backend == "local":
                outcomes += run_local(todo, out, workers, Path(entry), report, limit)
            elif backend == "ray":
                outcomes += run_ray(todo, out, workers, Path(entry), ray_address, report, limit)
            else:
                raise UsageError(f"--backend: expected local or ray, got {backend!r}")
    finally:
        for signum, handler in before.items():
            signal.signal(signum, handler)
    info = {**(info or {}), **gpu.summary(), "backend": backend, "workers": workers}
    manifest = _manifest(out, argv, info, outcomes, started)
    write_json_atomic(out / "manifest.json", manifest)
    stamp = started.replace(":", "").replace("-", "")
    (out / "_grid").mkdir(exist_ok=True)
    write_json_atomic(out / "_grid" / f"manifest-{stamp}.json", manifest)
    failed = [o for o in outcomes if o.status == "failed"]
    deferred = sum(o.status == "deferred" for o in outcomes)
    report(f"grid done: {sum(o.status == 'finished' for o in outcomes)} finished, "
           f"{sum(o.status == 'skipped' for o in outcomes)} skipped, {len(failed)} failed"
           + (f", {deferred} deferred (would not end within --hours {hours:g}; the same command starts them)"
              if deferred else "")
           + ("".join(f"\n  FAILED {o.job.label()}: {o.error.splitlines()[-1] if o.error else ''}" for o in failed)))
    return outcomes


# --------------------------------------------------------------------------------------------
# Tuning (Sec. IV-I, Table 1)
# --------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------
# Command line (run.py hands over argv when --algo has a comma or --seeds/--protocol/--report appear)
# --------------------------------------------------------------------------------------------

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
        # the issue spells it --report RUNS_DIR --out DIR; --report-out says the same
        explicit_out = any(t == "--out" or t.startswith("--out=") for t in argv)
        return report.main(ns.report, ns.report_out or (ns.out if explicit_out else None), family=ns.report_family)

    if ns.workers < 1:
        raise UsageError(f"--workers: must be >= 1, got {ns.workers}")
    if not (math.isfinite(ns.hours) and ns.hours >= 0):
        raise UsageError(f"--hours: expected a number of hours > 0 (0: no limit), got {ns.hours:g}")
    if ns.backend == "ray" and not ns.dry_run:
        try:                                  # before any folder is made, not once the grid has started
            import ray  # noqa: F401
        except ImportError:
            raise UsageError(f"--backend ray: the 'ray' package is missing; pip install {RAY_PIN}") from None
    seeds = parse_seeds(ns.seeds) if ns.seeds else None
    algos, tasks = _csv(ns.algo), _csv(ns.env)
    check_algorithms(algos)
    ablations = _csv(ns.ablation)
    for ab in ablations:
        ablation_variants("h-x", ab)             # validates the name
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
        known = _registry().all_tasks()
        for line in cost.dry_run_lines(jobs, {t: known[t] for t in {j.task for j in jobs}}, ns.out, ns.entry,
                                       lambda j: done_status(j, ns.out)[0]):
            print(line)
        return 0
    info = {"protocol": ns.protocol or "custom", "seeds": sorted({j.seed for j in jobs}),
            "ablations": ablations, "passthrough": list(passthrough), "notes": notes}
    outcomes = run_grid(jobs, ns.out, ns.workers, ns.backend, ns.ray_address, ns.entry, argv,
                        {**info, "hours": ns.hours}, hours=ns.hours)
    return 1 if any(o.status == "failed" for o in outcomes) else 0
