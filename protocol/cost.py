"""What a grid costs: CPU-hours per run from the CPU time this project measured for each (task,
algorithm) pair (bench/speeds.py writes protocol/speeds.json), for ``run.py --protocol ... --dry-run``.

    cpu_s(run) = budget x train_cpu_s_per_step + evaluations x episodes x eval_cpu_s_per_episode

The evaluation term takes the untrained policy's episode length for every evaluation (trained
policies may live longer, e.g. in Pong or Breakout, or shorter); checkpoints and logs are left out.
A pair without a measurement is marked and left out of the total.
"""
from __future__ import annotations

import json
import math
import statistics
from pathlib import Path

from protocol.jobs import flag_values

SPEEDS = Path(__file__).resolve().parent / "speeds.json"


def load_speeds(path: Path = SPEEDS) -> dict:
    try:
        return json.loads(Path(path).read_text()).get("pairs", {})
    except (OSError, ValueError):
        return {}


def evaluations(budget: int, eval_every: int) -> int:
    """Evaluations of a run: at step 0, every ``eval_every`` steps, and the final one at the budget."""
    return budget // eval_every + 1 + (budget % eval_every != 0)


def run_cpu_seconds(speed: dict | None, budget: int, eval_every: int, episodes: int) -> float:
    if not speed:
        return math.nan
    return (budget * speed["train_cpu_s_per_step"]
            + evaluations(budget, eval_every) * episodes * speed["eval_cpu_s_per_episode"])


def job_settings(job, task) -> tuple[int, int, int]:
    """(budget, eval_every, episodes) a grid job runs with: its flags, else the task's defaults (with
    run.py's rule that a budget shorter than ten intervals evaluates ten times)."""
    flags = flag_values(job.flags)
    budget = int(flags.get("total_steps", task.budget))
    every = int(flags.get("eval_every", task.eval_every if budget >= 10 * task.eval_every else max(1, budget // 10)))
    episodes = int(flags.get("eval_episodes", task.eval_episodes))
    return budget, every, episodes


def estimate(jobs, tasks: dict, speeds: dict | None = None) -> list[tuple[object, float]]:
    """(job, CPU seconds or NaN) for each job."""
    speeds = load_speeds() if speeds is None else speeds
    out = []
    for j in jobs:
        budget, every, episodes = job_settings(j, tasks[j.task])
        out.append((j, run_cpu_seconds(speeds.get(f"{j.task}|{j.algo}"), budget, every, episodes)))
    return out


def finished_cpu_seconds(folder: Path) -> tuple[float, int] | None:
    """(CPU seconds, agent steps) of the finished run in ``folder`` from its summary.json, or None."""
    try:
        summary = json.loads((Path(folder) / "summary.json").read_text())
        cpu, steps = float(summary["cpu_s"]), int(summary["budget_used"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return (cpu, steps) if summary.get("status", "finished") == "finished" and steps > 0 else None


def measured_rates(done: dict) -> dict[tuple[str, str], tuple[float, int]]:
    """(task, method) -> (median CPU seconds per agent step, evaluations included, over the finished
    runs; how many runs) from ``done``: job -> (CPU seconds, steps) of its finished run.  A grid's
    own finished runs price its remaining ones better than the short runs of speeds.json (no start-up
    share, the run's own evaluation schedule and the machine it ran on)."""
    per: dict[tuple[str, str], list[float]] = {}
    for job, (cpu, steps) in done.items():
        per.setdefault((job.task, job.method), []).append(cpu / steps)
    return {k: (statistics.median(v), len(v)) for k, v in per.items()}


def remaining_lines(done: dict, todo_estimates, cores=(2, 16, 64, 256)) -> list[str]:
    """What a resumed grid has done and has left: measured CPU-hours of the finished runs (``done``:
    job -> (CPU seconds, steps), or None where the summary records no CPU time), the estimate for
    the rest, and the wall-clock of the rest on N cores."""
    measured = [c[0] for c in done.values() if c is not None]
    known = [c for _, c in todo_estimates if math.isfinite(c)]
    left_h, longest_h = sum(known) / 3600, max(known, default=0.0) / 3600
    lines = [f"finished: {len(done)} runs, {sum(measured) / 3600:,.1f} CPU-hours measured"
             + (f" ({len(measured)} of them record it)" if len(measured) < len(done) else "")
             + f"; to run: {len(todo_estimates)} runs, about {left_h:,.1f} CPU-hours"]
    for n in cores:
        lines.append(f"  the rest on {n:>3} cores: at least {max(left_h / n, longest_h):,.1f} h")
    return lines


def summary_lines(estimates, cores=(2, 16, 64, 256)) -> list[str]:
    """The total, what is not measured, and the wall-clock on N single-thread cores (at best the total
    over N, never less than the longest run)."""
    known = [c for _, c in estimates if math.isfinite(c)]
    missing = sorted({f"{j.task}|{j.algo}" for j, c in estimates if not math.isfinite(c)})
    total_h = sum(known) / 3600
    longest_h = max(known, default=0.0) / 3600
    lines = [f"estimated CPU time: {total_h:,.1f} CPU-hours for {len(known)} runs (longest run {longest_h:,.1f} h)"]
    for n in cores:
        lines.append(f"  on {n:>3} cores (one run per core, Ray or --workers {n}): at least {max(total_h / n, longest_h):,.1f} h")
    if missing:
        lines.append(f"  not measured (left out of the total; python bench/speeds.py measures them): {', '.join(missing)}")
    return lines


def left_fraction(folder: Path, budget: int) -> float:
    """The share of a run still to do: 1 for a run that starts from scratch, 1 - step / budget for an
    interrupted run that continues from its checkpoint, with step its last evaluation's (evals.csv)."""
    from runkeeper.checkpoint import CHECKPOINT_FILE
    folder = Path(folder)
    if not (folder / CHECKPOINT_FILE).is_file() or budget <= 0:
        return 1.0
    try:
        rows = (folder / "evals.csv").read_text().split()
        step = int(float(rows[-1].split(",")[0])) if len(rows) > 1 else 0
    except (OSError, ValueError, IndexError):
        return 1.0
    return min(1.0, max(0.0, 1.0 - step / budget))


def finished_siblings(jobs, out, is_done, known: dict) -> dict:
    """job -> (CPU seconds, steps) for the finished runs in ``out`` of the same (task, method, flags)
    as a job but with seeds the grid did not ask for (``--seeds 7`` beside a finished seed 0), so that
    they price the grid's runs too; ``is_done`` tells whether such a run has the job's configuration."""
    import dataclasses
    found, seen = {}, set()
    for j in jobs:
        parent = Path(j.folder(out)).parent
        if (parent, j.flags) in seen:
            continue
        seen.add((parent, j.flags))
        for d in sorted(parent.glob("seed*")):
            if not d.name[4:].isdigit():
                continue
            other = dataclasses.replace(j, seed=int(d.name[4:]))
            if other not in known and other not in found and is_done(other):
                found[other] = finished_cpu_seconds(d)
    return found


def machine_ratios(out, tasks, speeds: dict | None = None) -> dict[str, list[float]]:
    """task -> measured / speeds.json CPU time of each finished run in ``out/<task>/``, whatever its
    method (its config.json says which algorithm, budget and evaluations speeds.json would price):
    how much faster or slower the study's machine is than the one speeds.json was measured on."""
    speeds = load_speeds() if speeds is None else speeds
    ratios: dict[str, list[float]] = {}
    for task in tasks:
        for folder in sorted(Path(out, task).glob("*/seed*")):
            got = finished_cpu_seconds(folder)
            try:
                args = json.loads((folder / "config.json").read_text())["args"]
                est = run_cpu_seconds(speeds.get(f"{task}|{args['algo']}"), int(args["total_steps"]),
                                      int(args["eval_every"]), int(args["eval_episodes"]))
            except (OSError, ValueError, KeyError, TypeError):
                continue
            if got is not None and est > 0:
                ratios.setdefault(task, []).append(got[0] / est)
    return ratios


def price(jobs, tasks: dict, out, is_done) -> tuple[dict, dict]:
    """(done, priced).  ``done``: job -> (CPU seconds, steps) of its finished run, or None where its
    summary records no CPU time.  ``priced``: job -> (CPU seconds still to run, how it was priced) for
    the others: at the median rate of the (task, method)'s finished runs in ``out`` (the grid's own and
    ``finished_siblings``) where it has any; else by speeds.json, scaled where the task has finished
    runs in ``out`` by their median ``machine_ratios``; times the share a checkpointed run has left; NaN where neither knows the pair or the task
    is not in ``tasks``."""
    done = {j: finished_cpu_seconds(j.folder(out)) for j in jobs if is_done(j)}
    measured = {j: c for j, c in {**finished_siblings(jobs, out, is_done, done), **done}.items() if c is not None}
    rates = measured_rates(measured)
    ratios = machine_ratios(out, {j.task for j in jobs if j.task in tasks and (j.task, j.method) not in rates})
    priced = {}
    for j in jobs:
        if j in done or j in priced:
            continue
        if j.task not in tasks:
            priced[j] = (math.nan, "")
            continue
        (_, cpu_s), = estimate([j], tasks)
        budget = job_settings(j, tasks[j.task])[0]
        how = []
        rate = rates.get((j.task, j.method))
        if rate is not None:
            cpu_s = rate[0] * budget
            how.append(f"rate of {rate[1]} finished run{'s' * (rate[1] != 1)}")
        elif ratios.get(j.task):
            r = statistics.median(ratios[j.task])
            cpu_s *= r
            n = len(ratios[j.task])
            how.append(f"speeds.json x {r:.2f}, the ratio of {n} finished run{'s' * (n != 1)} of the task")
        left = 1.0 if "--fresh" in j.flags else left_fraction(j.folder(out), budget)   # --fresh: from scratch
        if left < 1:
            cpu_s *= left
            how.append(f"{1 - left:.0%} done")
        priced[j] = (cpu_s, ", ".join(how))
    return done, priced


def dry_run_lines(jobs, tasks: dict, out, entry, is_done) -> list[str]:
    """What ``--dry-run`` prints: each job's command with its CPU cost (``price``), then the totals.

    A job ``is_done`` in ``out`` shows its measured CPU time (or, for an older summary without
    cpu_s, its speeds.json estimate); with finished runs the totals are also split into finished
    and to-run."""
    done, priced = price(jobs, tasks, out, is_done)
    by_speeds = dict(estimate(list(done), tasks))
    lines, every, todo = [], [], []
    for j in jobs:
        if j in done:
            cpu_s = done[j][0] if done[j] else by_speeds[j]
            est = (f"finished, {cpu_s / 3600:.2f} CPU-h measured" if done[j] else
                   f"finished, no cpu_s recorded (~{cpu_s / 3600:.2f} CPU-h by speeds.json)")
        else:
            cpu_s, how = priced[j]
            todo.append((j, cpu_s))
            est = "not measured" if cpu_s != cpu_s else f"~{cpu_s / 3600:.2f} CPU-h" + (f" ({how})" if how else "")
        every.append((j, cpu_s))
        lines.append(" ".join(j.command(Path(out).resolve(), entry)) + f"    # {est}")
    lines += summary_lines(every)
    if done:
        lines += remaining_lines(done, todo)
    return lines
