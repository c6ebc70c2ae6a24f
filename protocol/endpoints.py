"""The three pre-registered endpoints of Sec. V-D (and Sec. IV-F), computed from run folders.

    steps to 80%   per seed: the first step at which the evaluation curve reaches the threshold
                   of its *baseline* (the parent algorithm on the same task), by linear
                   interpolation between adjacent checkpoints; the full budget if never reached.
    final score    per seed: the mean of the last five evaluations.
    stability      per method and task: std / |mean| over seeds of the final score.

The threshold rule (docs/design.md §5):

    curve      = the baseline's seed-mean evaluation curve (seeds put on one step grid)
    ma         = its trailing moving average, window k = ceil(10% of the evaluations)
    plateau    = mean of ma over the last k evaluations (the last 10%)
    s0         = the first evaluation's seed-mean
    threshold  = s0 + 0.8 * (plateau - s0)

With s0 = 0 this is 80% of the plateau; for negative returns (Pong starts near -21) it is still
"80% of the way from where the baseline started to where it ended".  If the baseline never
improved (plateau <= s0) the threshold is at or below s0 and every run "crosses" at its first
evaluation: ``Threshold.degenerate`` is True and the report says so.

Readings where the paper is silent (README, "Deviations and readings": Sec. V-D, threshold and
plateau; README, "Deviations and readings": Sec. V-D, runs the report uses):

* Which runs count: ``load_run`` takes a run only when its summary.json is an object with
  ``"status": "finished"``; evaluation rows whose step or return is not finite are dropped (and
  named in ``RunRecord.dropped``); ``screen_lengths`` leaves out a run whose evaluations end
  elsewhere than its method's other seeds unless it early-stopped.

* Early-stopped runs: the curve simply ends at ``budget_used``.  For the seed-mean curve (plateau,
  learning-curve figures) the last value is carried forward to the budget, i.e. the policy is taken
  to stay where it stopped.  Steps to 80%: a run that crossed before stopping keeps its crossing
  step; one that stopped without crossing gets the full budget (as "never crossed").  Final score:
  the mean of the last five evaluations it *did* make (the same number summary.json holds).
* Stability divides by |mean| so that a method with negative final scores (Pong, LunarLander early
  on) still gets a positive coefficient of variation; when |mean| < 1e-8 the ratio is undefined
  and returned as NaN (the report writes "n/a").  Standard deviation over seeds uses ddof = 1.
* Seeds that evaluated at slightly different steps are put on the grid of the run with the most
  evaluations by linear interpolation (``np.interp``, which carries the end values forward).
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

THRESHOLD_FRACTION = 0.8
PLATEAU_FRACTION = 0.1
FINAL_EVALS = 5


# --------------------------------------------------------------------------------------------
# Reading a run folder (the contract of runkeeper/runlog.py)
# --------------------------------------------------------------------------------------------

@dataclass
class RunRecord:
    """One finished run: its evaluation curve plus summary.json and config.json."""

    path: Path
    task: str
    method: str            # the algorithm folder name: algo or algo+tag
    algo: str
    tag: str
    seed: int
    steps: np.ndarray      # evaluation steps (agent steps), increasing
    returns: np.ndarray    # mean native return of each evaluation (finite)
    summary: dict
    config: dict = field(default_factory=dict)
    dropped: list = field(default_factory=list)   # evals.csv rows left out, one line each saying why

    @property
    def budget(self) -> int:
        return int(self.summary.get("budget") or (self.steps[-1] if len(self.steps) else 0))

    @property
    def budget_used(self) -> int:
        return int(self.summary.get("budget_used") or self.budget)

    @property
    def domain(self) -> str:
        task = self.config.get("task", {})
        return str(task.get("domain", "other") if isinstance(task, dict) else "other")

    @property
    def early_stopped(self) -> bool:
        return bool(self.summary.get("early_stopped", False))

    @property
    def label(self) -> str:
        return f"{self.task}/{self.method}/seed{self.seed}"


class RunFolderError(ValueError):
    """A run folder that cannot be used (no summary.json, a failed run, empty evals.csv, ...)."""


def read_evals(path: Path, problems: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(steps, return_mean) from an evals.csv, sorted by step; duplicated steps keep the last row.

    Rows that cannot be read (a killed writer's half-written last line) and rows whose step or
    return_mean is not a finite number (a diverged evaluation: NaN, inf) are left out; when
    ``problems`` is a list, one line per such row is appended to it.  A NaN left in would make the
    baseline's plateau NaN (every run "never crossed") or a crossing step NaN.
    """
    rows: dict[int, float] = {}
    with open(path, newline="") as fh:
        for line, row in enumerate(csv.DictReader(fh), start=2):
            try:
                step, value = float(row["step"]), float(row["return_mean"])
            except (KeyError, TypeError, ValueError):
                if problems is not None:
                    problems.append(f"evals.csv line {line} unreadable ({','.join(str(v) for v in row.values())!r})")
                continue
            if not (math.isfinite(step) and math.isfinite(value)):
                if problems is not None:
                    problems.append(f"evals.csv line {line}: step {row['step']}, return_mean {row['return_mean']} "
                                    "is not a finite number")
                continue
            rows[int(step)] = value
    steps = np.array(sorted(rows), dtype=np.float64)
    return steps, np.array([rows[int(s)] for s in steps], dtype=np.float64)


def _read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{path.parent}: {what} is not valid JSON ({exc}); rewrite or remove the folder") from None
    if not isinstance(data, dict):
        raise RunFolderError(f"{path.parent}: {what} holds a JSON {type(data).__name__}, expected an object "
                             "(runkeeper/runlog.py writes one); rewrite or remove the folder")
    return data


def load_run(folder: str | Path) -> RunRecord:
    """Read ``<out>/<task>/<algo>[+<tag>]/seed<k>/``; raise ``RunFolderError`` unless it finished.

    A run counts only if its summary.json is an object with ``"status": "finished"`` (a run that
    ended with ``"failed"`` -- e.g. a non-finite loss -- is not used) and its evals.csv holds at
    least one finite evaluation; the rows left out of evals.csv are listed in ``RunRecord.dropped``.
    """
    folder = Path(folder)
    summary_path = folder / "summary.json"
    if not summary_path.exists():
        raise RunFolderError(f"{folder}: no summary.json (the run did not finish, or crashed)")
    summary = _read_json(summary_path, "summary.json")
    status = summary.get("status")
    if status != "finished":
        why = f": {summary['reason']}" if summary.get("reason") else ""
        raise RunFolderError(f"{folder}: summary.json says status {status!r}, not 'finished'{why}")
    config = _read_json(folder / "config.json", "config.json") if (folder / "config.json").exists() else {}
    if not (folder / "evals.csv").exists():
        raise RunFolderError(f"{folder}: no evals.csv")
    dropped: list[str] = []
    steps, returns = read_evals(folder / "evals.csv", dropped)
    if len(steps) == 0:
        raise RunFolderError(f"{folder}: evals.csv has no finite evaluation rows"
                             + (f" ({len(dropped)} left out)" if dropped else ""))
    method = folder.parent.name
    algo, _, tag = method.partition("+")
    task_cfg = config.get("task", {}) if isinstance(config.get("task", {}), dict) else {}
    task = str(summary.get("task") or task_cfg.get("name") or folder.parent.parent.name)
    try:
        seed = int(summary.get("seed", folder.name.removeprefix("seed")))
    except (TypeError, ValueError):
        raise RunFolderError(f"{folder}: no integer seed in summary.json or the folder name") from None
    return RunRecord(folder, task, method, algo, tag, seed, steps, returns, summary, config, dropped)


def discover(root: str | Path) -> tuple[list[RunRecord], list[str]]:
    """Every run folder ``<root>/<task>/<method>/seed<k>`` (the layout of runkeeper/runlog.py).

    Returns the readable, finished runs and one line per folder left out, saying why.
    """
    root = Path(root)
    runs, skipped = [], []
    marks = ("config.json", "summary.json", "evals.csv")
    # exactly <root>/<task>/<method>/seed<k>: deeper folders (e.g. <root>/tune/...) are other grids
    folders = sorted(p for p in root.glob("*/*/seed*") if p.is_dir() and any((p / m).exists() for m in marks))
    for folder in folders:
        try:
            runs.append(load_run(folder))
        except (RunFolderError, OSError) as exc:
            skipped.append(str(exc))
    return runs, skipped


def screen_lengths(runs: Sequence[RunRecord]) -> tuple[list[RunRecord], list[str], list[str]]:
    """Runs that end where the other seeds of their (task, method) end; (kept, left_out, flagged).

    Within each (task, method), the reference is the median last evaluation step of its seeds that
    were not early-stopped and the tolerance half of the median evaluation interval.  A run that ends earlier or later than
    that without saying ``early_stopped`` (a truncated evals.csv, a different --total-steps, rows
    left out at the end) is left out: its "final score" would be read at another point of training.
    An early-stopped run (Sec. V-C) is kept and flagged: it keeps its crossing, its final score is
    that of its last five evaluations, and the seed-mean curves carry its last value forward.
    """
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for r in runs:
        groups.setdefault((r.task, r.method), []).append(r)
    kept, left, flagged = [], [], []
    for key in sorted(groups):
        rs = sorted(groups[key], key=lambda r: r.seed)
        if len(rs) < 2:
            kept += rs
            continue
        ends = np.array([r.steps[-1] for r in rs])
        full = [e for r, e in zip(rs, ends) if not r.early_stopped]
        if not full:                                  # every seed early-stopped: nothing to hold them to
            kept += rs
            flagged.append(f"{key[0]}/{key[1]}: every seed early-stopped (at steps {sorted(int(e) for e in ends)}); "
                           "their last values are carried forward in the seed-mean curves")
            continue
        ref = float(np.median(full))
        gaps = np.concatenate([np.diff(r.steps) for r in rs if len(r.steps) > 1] or [np.zeros(0)])
        tol = 0.5 * float(np.median(gaps)) if len(gaps) else 0.0
        for r, end in zip(rs, ends):
            if abs(end - ref) <= tol:
                kept.append(r)
            elif end < ref and r.early_stopped:
                kept.append(r)
                flagged.append(f"{r.label}: early-stopped at step {int(end)} (the other seeds reach {int(ref)}); "
                               "its last value is carried forward in the seed-mean curves")
            else:
                extra = f", after {len(r.dropped)} evals.csv row(s) were left out" if r.dropped else ""
                left.append(f"{r.label}: its evaluations end at step {int(end)}{extra}, the other seeds' at "
                            f"{int(ref)}, and summary.json does not say early_stopped; left out")
    return kept, left, flagged


# --------------------------------------------------------------------------------------------
# Curves
# --------------------------------------------------------------------------------------------

def seed_matrix(runs: Sequence[RunRecord], budget: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Put the seeds' curves on one step grid: (grid [T], values [n_seeds, T]).

    The grid is the step list of the run with the most evaluations (extended to ``budget`` if
    that run stopped early); shorter (early-stopped) curves carry their last value forward.
    """
    if not runs:
        raise ValueError("seed_matrix: no runs")
    ref = max(runs, key=lambda r: (len(r.steps), r.steps[-1]))
    grid = ref.steps.copy()
    budget = budget if budget is not None else max(r.budget for r in runs)
    if budget and grid[-1] < budget and any(r.summary.get("early_stopped") for r in runs):
        step = np.median(np.diff(grid)) if len(grid) > 1 else budget - grid[-1]
        extra = np.arange(grid[-1] + step, budget + 0.5 * step, step)
        grid = np.concatenate([grid, np.minimum(extra, budget)])
        grid = np.unique(grid)
    values = np.stack([np.interp(grid, r.steps, r.returns) for r in runs])
    return grid, values


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average; the first points average what is available."""
    y = np.asarray(y, dtype=np.float64)
    c = np.cumsum(np.insert(y, 0, 0.0))
    idx = np.arange(1, len(y) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


@dataclass(frozen=True)
class Threshold:
    s0: float
    plateau: float
    value: float
    degenerate: bool        # plateau <= s0: the baseline never improved on its first evaluation


def threshold_from_curve(curve: np.ndarray, fraction: float = THRESHOLD_FRACTION,
                         plateau_fraction: float = PLATEAU_FRACTION) -> Threshold:
    """The threshold rule of docs/design.md §5 applied to a seed-mean curve."""
    curve = np.asarray(curve, dtype=np.float64)
    k = max(1, math.ceil(plateau_fraction * len(curve)))
    plateau = float(np.mean(moving_average(curve, k)[-k:]))
    s0 = float(curve[0])
    return Threshold(s0, plateau, s0 + fraction * (plateau - s0), plateau <= s0)


def baseline_threshold(baseline_runs: Sequence[RunRecord]) -> Threshold:
    _, values = seed_matrix(baseline_runs)
    return threshold_from_curve(values.mean(axis=0))


def steps_to_threshold(steps: np.ndarray, returns: np.ndarray, threshold: float, budget: float) -> tuple[float, bool]:
    """First crossing of ``threshold`` by linear interpolation; (budget, False) if never crossed."""
    steps = np.asarray(steps, dtype=np.float64)
    returns = np.asarray(returns, dtype=np.float64)
    hit = np.nonzero(returns >= threshold)[0]
    if len(hit) == 0:
        return float(budget), False
    i = int(hit[0])
    if i == 0:
        return float(steps[0]), True
    x0, x1, y0, y1 = steps[i - 1], steps[i], returns[i - 1], returns[i]
    return float(x0 + (threshold - y0) / (y1 - y0) * (x1 - x0)), True


def steps_first_evaluation(steps: np.ndarray, returns: np.ndarray, threshold: float,
                           budget: float) -> tuple[float, bool]:
    """The step of the first evaluation at or above ``threshold``, no interpolation (the second
    reading of the steps endpoint beside ``steps_to_threshold``); (budget, False) if none is."""
    hit = np.nonzero(np.asarray(returns, dtype=np.float64) >= threshold)[0]
    if len(hit) == 0:
        return float(budget), False
    return float(np.asarray(steps, dtype=np.float64)[int(hit[0])]), True


def final_score(returns: np.ndarray, last: int = FINAL_EVALS) -> float:
    """Mean of the last five evaluations (Sec. V-D ii)."""
    returns = np.asarray(returns, dtype=np.float64)
    return float(np.mean(returns[-last:]))


def stability(final_scores: Iterable[float], eps: float = 1e-8) -> float:
    """std / |mean| over seeds (ddof = 1); NaN when fewer than two seeds or |mean| < eps."""
    x = np.asarray(list(final_scores), dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) < 2 or abs(x.mean()) < eps:
        return float("nan")
    return float(np.std(x, ddof=1) / abs(x.mean()))


def cpu_capability(config: dict) -> str:
    """The vector instructions of the CPU a run ran on (config.json's machine.cpu_capability), or
    'not recorded' for a run made before config.json held it."""
    machine = config.get("machine") if isinstance(config.get("machine"), dict) else {}
    return str(machine.get("cpu_capability") or "not recorded")


def run_endpoints(run: RunRecord, thr: Threshold | None) -> dict:
    """The per-run endpoints (one row of per_run.csv)."""
    if thr is None:
        steps80, crossed, first = float("nan"), False, float("nan")
    else:
        steps80, crossed = steps_to_threshold(run.steps, run.returns, thr.value, run.budget)
        first = steps_first_evaluation(run.steps, run.returns, thr.value, run.budget)[0]
    return {"task": run.task, "domain": run.domain, "method": run.method, "algo": run.algo, "tag": run.tag,
            "seed": run.seed, "steps_to_80": steps80, "crossed": crossed, "steps_first_eval": first,
            "threshold": thr.value if thr else float("nan"), "final_score": final_score(run.returns),
            "budget": run.budget, "budget_used": run.budget_used,
            "early_stopped": run.early_stopped,
            "evaluations": len(run.steps), "wall_s": float(run.summary.get("wall_s", float("nan"))),
            "cpu_s": float(run.summary.get("cpu_s") if run.summary.get("cpu_s") is not None else float("nan")),
            "cpu_kind": cpu_capability(run.config),
            "status": run.summary.get("status", ""),
            # <task>/<method>/seed<k> inside the runs folder, however that folder was spelled
            "path": "/".join(Path(run.path).parts[-3:])}
