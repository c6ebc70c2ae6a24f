"""The studies a grid can run: the ablations of an H-variant (Sec. IV-G, Sec. VIII-A), the plain
algos x tasks x seeds grid, and the named protocols of ``--protocol`` (the paper's, the reduced-budget
replication ``small``, its ``powered`` follow-up, the paper's own tasks ``paper-tasks``, the memory's
two readings of unvisited slots ``unseen``, and ``quick``) with their tasks, pairs, seeds and budgets.
"""
from __future__ import annotations

import itertools
from typing import Sequence

from hp_hr.variants import SECONDARY, base_of
from protocol.jobs import Job, _dedupe, _registry
from runkeeper.cli import UsageError
from runkeeper.seeding import PAPER_SEEDS

# Sec. IV-G / Sec. VIII-A: the strengths of the beta0 and lambda grids (also Table 1's tuning grid),
# the components --drop can leave out, and the share of predicates the stress test corrupts
STRENGTH_GRID = (0.25, 0.5, 0.75, 1.0)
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

# --protocol unseen: the memory's two readings of an unvisited (s, a) slot (--unseen zero, the
# default, and shrink; hp_hr/memory.py) on the H-variant of three of the small study's pairs, at its
# budgets, tagged by the reading; the seeds are the powered study's first five, so that the zero arm
# repeats the powered runs bit for bit (results/unseen/analyse.py checks it where both are present)
UNSEEN_TASKS = {"CartPole-v1": "h-dqn", "LunarLander-v2": "h-ppo", "MiniGrid-DoorKey-5x5": "h-ppo"}
UNSEEN_READINGS = ("zero", "shrink")
UNSEEN_SEEDS = tuple(range(POWERED_SEED_START, POWERED_SEED_START + 5))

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


PROTOCOLS = ("paper", "small", "powered", "paper-tasks", "unseen", "quick")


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
    elif name == "unseen":
        plan = {t: ((), small_flags(t, algo)) for t, algo in UNSEEN_TASKS.items()}
        per_task = {t: UNSEEN_SEEDS for t in UNSEEN_TASKS}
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
        if name == "unseen":
            variants = [(UNSEEN_TASKS[task], r, ("--unseen", r)) for r in UNSEEN_READINGS]
        if name == "small" and columns == "all":
            variants += [(m, "", ()) for m in SMALL_TASKS[task]["also"]]
            variants += [(m, "hp-only", ("--lam", "0")) for m in SMALL_TASKS[task]["hp_only"]]
        task_jobs = []
        for algo, tag, extra in dict.fromkeys(variants):
            if algos and algo not in algos:
                continue
            own = small_flags(task, algo) if name in ("small", "powered", "unseen") else pflags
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
