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

Readings where the paper is silent (README, "Deviations and readings"):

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
    returns: np.ndarray    # mean native return of each evaluation
    summary: dict
    config: dict = field(default_factory=dict)

    @property
    def budget(self) -> int:
        return int(self.summary.get("budget") or (self.steps[-1] if len(self.steps) else 0))

    @property
    def budget_used(self) -> int:
        return int(self.summary.get("budget_used") or self.budget)

    @property
    def domain(self) -> str:
        return str(self.config.get("task", {}).get("domain", "other"))


class RunFolderError(ValueError):
    """A run folder that cannot be read (no summary.json, empty evals.csv, ...)."""


def read_evals(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(steps, return_mean) from an evals.csv, sorted by step; duplicated steps keep the last row."""
    rows: dict[int, float] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            try:
                rows[int(float(row["step"]))] = float(row["return_mean"])
            except (KeyError, TypeError, ValueError):
                continue        # a half-written last line of a killed run
    steps = np.array(sorted(rows), dtype=np.float64)
    return steps, np.array([rows[int(s)] for s in steps], dtype=np.float64)


def load_run(folder: str | Path) -> RunRecord:
    """Read ``<out>/<task>/<algo>[+<tag>]/seed<k>/``; raise ``RunFolderError`` if it did not finish."""
    folder = Path(folder)
    summary_path = folder / "summary.json"
    if not summary_path.exists():
        raise RunFolderError(f"{folder}: no summary.json (the run did not finish, or crashed)")
    summary = json.loads(summary_path.read_text())
    config = json.loads((folder / "config.json").read_text()) if (folder / "config.json").exists() else {}
    if not (folder / "evals.csv").exists():
        raise RunFolderError(f"{folder}: no evals.csv")
    steps, returns = read_evals(folder / "evals.csv")
    if len(steps) == 0:
        raise RunFolderError(f"{folder}: evals.csv has no evaluation rows")
    method = folder.parent.name
    algo, _, tag = method.partition("+")
    task = str(summary.get("task") or config.get("task", {}).get("name") or folder.parent.parent.name)
    seed = int(summary.get("seed", folder.name.removeprefix("seed")))
    return RunRecord(folder, task, method, algo, tag, seed, steps, returns, summary, config)


def discover(root: str | Path) -> tuple[list[RunRecord], list[str]]:
    """Every run folder ``<root>/<task>/<method>/seed<k>`` (the layout of runkeeper/runlog.py).

    Returns the readable runs and one line per folder left out, saying why.
    """
    root = Path(root)
    runs, skipped = [], []
    marks = ("config.json", "summary.json", "evals.csv")
    # exactly <root>/<task>/<method>/seed<k>: deeper folders (e.g. <root>/tune/...) are other grids
    folders = sorted(p for p in root.glob("*/*/seed*") if p.is_dir() and any((p / m).exists() for m in marks))
    for folder in folders:
        try:
            runs.append(load_run(folder))
        except (RunFolderError, json.JSONDecodeError, OSError) as exc:
            skipped.append(str(exc))
    return runs, skipped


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


def run_endpoints(run: RunRecord, thr: Threshold | None) -> dict:
    """The per-run endpoints (one row of per_run.csv)."""
    if thr is None:
        steps80, crossed = float("nan"), False
    else:
        steps80, crossed = steps_to_threshold(run.steps, run.returns, thr.value, run.budget)
    return {"task": run.task, "domain": run.domain, "method": run.method, "algo": run.algo, "tag": run.tag,
            "seed": run.seed, "steps_to_80": steps80, "crossed": crossed,
            "threshold": thr.value if thr else float("nan"), "final_score": final_score(run.returns),
            "budget": run.budget, "budget_used": run.budget_used,
            "early_stopped": bool(run.summary.get("early_stopped", False)),
            "evaluations": len(run.steps), "wall_s": float(run.summary.get("wall_s", float("nan"))),
            "status": run.summary.get("status", ""), "path": str(run.path)}
