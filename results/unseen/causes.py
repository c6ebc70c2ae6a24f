"""Why two of the four named sub-scores read as one signal: each suspected cause undone on the same
decisions of one run per task.

    python results/unseen/causes.py --record   # three probe runs (minutes each), into results/unseen/causes/
    python results/unseen/causes.py            # the table: results/unseen/report/causes.csv and causes.md

The report's component table (protocol/components.py) correlates the chosen action's clipped
z-scores h_hat_k over the audited decisions. Four readings of the prior could make two terms move
together without the task giving them one cause: the memory's reading of a slot it never visited
(count 0 and every statistic 0), the variance of the TD error that sama and danda both carry, the
clip at +-1, and the z-score's window (mean and deviation over the whole run, so a term that drifts
as training goes on is pushed to one side for long stretches). ``--record`` runs the H-variant of
each task on seed 1000 at the small study's flags on the numpy reference path with a probe that,
at every audited decision drawn with beta_t > 0 (sampled, or DQN's exploratory branch), keeps the
chosen action's raw sub-scores h_k, its z-scores before the clip, the slot's visit count, the
TD-error variance and danda's A_hat. The probe only reads: the run's evals.csv equals the powered
study's run of the same seed (``repeats_powered``). The analysis then correlates the same decisions
under each reading with one cause undone:

- ``as run``: clip(z), what the report's table reads;
- ``no clip``: z;
- ``visited only``: clip(z) over the decisions whose chosen slot had a visit;
- ``windowed z``: the raw h_k z-scored against the previous ``WINDOW`` probed decisions only, clipped;
- ``visited only + windowed z``: both of the last two at once;
- ``no shared variance``: sama without its -Var[delta] (= -eta * violation) and danda without its
  -kappa Var[delta] (= A_hat), z-scored over the run as recorded and clipped; the other terms as run.

A reading on one run's recorded decisions: the trajectory stays the one the default reading made.
``--unseen shrink`` (results/unseen/analyse.py) changes the run itself.
"""
from __future__ import annotations

import argparse
import csv
import gzip
import io
import itertools
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

NAMES = ("sama", "dana", "bheda", "danda")
PAIRS = [f"r_{a}_{b}" for a, b in itertools.combinations(NAMES, 2)]
TASKS = {"CartPole-v1": "h-dqn", "LunarLander-v2": "h-ppo", "MiniGrid-DoorKey-5x5": "h-ppo"}
SEED = 1000
WINDOW = 100                         # probed decisions (every 25th step of sub-env 0: about 2,500 steps)
READINGS = ("as run", "no clip", "visited only", "windowed z", "visited only + windowed z", "no shared variance")
FIELDS = (["step", "action", "beta", "count", "var_delta", "a_hat"] + [f"raw_{k}" for k in NAMES]
          + [f"z_{k}" for k in NAMES])
COLS = ["task", "reading", "decisions"] + PAIRS


# --------------------------------------------------------------------------------------------
# Recording: one probe run per task
# --------------------------------------------------------------------------------------------

def _install_probe(rows: list[dict]):
    """Wrap the reference path's raw sub-scores and z-scores and the audit's sampled decisions so that
    each audited decision appends one row; returns a function that removes the wrappers."""
    from hp_hr import hooks
    from hp_hr.prior import HeuristicPrior
    from runkeeper.audit import Audit
    last: dict = {}
    raw_subscores, normalise, decision = hooks.raw_subscores, HeuristicPrior.normalise, Audit.decision

    def probed_raw(stats, advantage, eta=1.0, kappa=0.5, *rest):
        raw = raw_subscores(stats, advantage, eta, kappa, *rest)
        a_hat = stats.delta_mean if advantage is None else np.asarray(advantage, dtype=np.float64)
        last.update(raw=raw.copy(), count=stats.count.copy(), var=stats.delta_var.copy(), a_hat=np.array(a_hat))
        return raw

    def probed_normalise(self, raw, update=True):
        out = normalise(self, raw, update)
        last["z"] = (np.asarray(raw, dtype=np.float64) - self.norm.mean) / self.norm.std   # before the clip
        return out

    def probed_decision(self, step, obs, action, logits, h_hat, beta, branch="sample"):
        if self.log.decision_due(step) and beta > 0 and branch in ("sample", "explore") and "z" in last:
            a = int(np.asarray(action)[0])
            rows.append({"step": int(step), "action": a, "beta": float(beta), "count": float(last["count"][0, a]),
                         "var_delta": float(last["var"][0, a]), "a_hat": float(last["a_hat"][0, a]),
                         **{f"raw_{k}": float(last["raw"][0, a, i]) for i, k in enumerate(NAMES)},
                         **{f"z_{k}": float(last["z"][0, a, i]) for i, k in enumerate(NAMES)}})
        return decision(self, step, obs, action, logits, h_hat, beta, branch)

    hooks.raw_subscores, HeuristicPrior.normalise, Audit.decision = probed_raw, probed_normalise, probed_decision

    def remove():
        hooks.raw_subscores, HeuristicPrior.normalise, Audit.decision = raw_subscores, normalise, decision
    return remove


def record(task: str, out_dir: Path) -> dict:
    """One probe run of ``task``'s H-variant; writes ``out_dir/<task>.csv.gz`` and returns its facts."""
    import run
    from protocol.studies import small_flags
    sys.path.insert(0, str(HERE))
    from analyse import _evals          # an evals.csv without its time columns (analyse.py)
    algo, rows = TASKS[task], []
    remove = _install_probe(rows)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            argv = ["--algo", algo, "--env", task, "--seed", str(SEED), "--out", tmp, *small_flags(task, algo), "--quiet"]
            assert run.main(argv) == 0, f"the probe run of {task} failed"
            evals = next(Path(tmp).glob(f"*/{algo}/seed{SEED}/evals.csv"))
            powered = REPO / "results" / "powered" / task / algo / f"seed{SEED}" / "evals.csv"
            repeats = int(_evals(evals) == _evals(powered)) if powered.is_file() else -1
    finally:
        remove()
    save(rows, repeats, out_dir / f"{task}.csv.gz")
    return {"task": task, "decisions": len(rows), "repeats_powered": repeats}


def save(rows: list[dict], repeats: int, path: Path) -> None:
    """One probe file: a first line with repeats_powered, then the FIELDS of each probed decision."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["repeats_powered", repeats])
    w.writerow(FIELDS)
    for r in rows:
        w.writerow([repr(float(r[f])) if f not in ("step", "action") else int(r[f]) for f in FIELDS])
    path.parent.mkdir(parents=True, exist_ok=True)
    # no file name and mtime 0 in the gzip header: the same decisions give the same bytes anywhere
    with path.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as fh:
        fh.write(buf.getvalue().encode())


def load(path: Path) -> tuple[int, dict[str, np.ndarray]]:
    """(repeats_powered: 1 yes, 0 no, -1 not checked; the recorded columns) of one probe file."""
    with gzip.open(path, "rt") as fh:
        lines = list(csv.reader(fh))
    repeats = int(lines[0][1])
    head, body = lines[1], np.array(lines[2:], dtype=np.float64).reshape(-1, len(lines[1]))
    return repeats, {c: body[:, i] for i, c in enumerate(head)}


# --------------------------------------------------------------------------------------------
# The readings
# --------------------------------------------------------------------------------------------

def _clip(z: np.ndarray) -> np.ndarray:
    return np.clip(z, -1.0, 1.0)


def _running_z(x: np.ndarray) -> np.ndarray:
    """Each column z-scored against every earlier-or-equal row's mean and deviation (the run's kind
    of normaliser, over the recorded decisions)."""
    n = np.arange(1, len(x) + 1)[:, None]
    mean = np.cumsum(x, 0) / n
    var = np.maximum(np.cumsum(x * x, 0) / n - mean ** 2, 0.0)
    return (x - mean) / np.sqrt(var + 1e-8)


def _windowed_z(x: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Each row z-scored against the previous ``window`` rows (itself included); the first rows use
    what there is."""
    out = np.zeros_like(x)
    for t in range(len(x)):
        past = x[max(0, t - window + 1):t + 1]
        out[t] = (x[t] - past.mean(0)) / np.sqrt(past.var(0) + 1e-8)
    return out


def readings(cols: dict[str, np.ndarray], eta: float = 1.0, kappa: float = 0.5) -> dict[str, np.ndarray]:
    """The chosen action's four terms ``[n, 4]`` under each reading of READINGS (the module doc)."""
    z = np.stack([cols[f"z_{k}"] for k in NAMES], 1)
    raw = np.stack([cols[f"raw_{k}"] for k in NAMES], 1)
    no_var = raw.copy()
    no_var[:, 0] += cols["var_delta"]                    # sama + Var = -eta * violation
    no_var[:, 3] += kappa * cols["var_delta"]            # danda + kappa Var = A_hat
    shared = _clip(z).copy()
    shared[:, [0, 3]] = _clip(_running_z(no_var[:, [0, 3]]))
    visited = cols["count"] > 0
    windowed = _clip(_windowed_z(raw))
    return {"as run": _clip(z), "no clip": z, "visited only": _clip(z)[visited], "windowed z": windowed,
            "visited only + windowed z": windowed[visited], "no shared variance": shared}


def correlations(terms: np.ndarray) -> dict[str, float]:
    out = {}
    for (i, a), (j, b) in itertools.combinations(enumerate(NAMES), 2):
        x, y = terms[:, i], terms[:, j]
        out[f"r_{a}_{b}"] = float(np.corrcoef(x, y)[0, 1]) if len(x) > 2 and x.std() > 0 and y.std() > 0 else math.nan
    return out


def table(folder: Path) -> tuple[list[dict], list[dict]]:
    """(one row per task and reading, one row of facts per task) from the probe files in ``folder``."""
    rows, facts = [], []
    for task in TASKS:
        path = folder / f"{task}.csv.gz"
        if not path.is_file():
            continue
        repeats, cols = load(path)
        for name, terms in readings(cols).items():
            rows.append({"task": task, "reading": name, "decisions": len(terms), **correlations(terms)})
        facts.append({"task": task, "algo": TASKS[task], "seed": SEED, "decisions": len(cols["step"]),
                      "unseen": float(np.mean(cols["count"] == 0)), "repeats_powered": repeats})
    return rows, facts


def write(rows: list[dict], facts: list[dict], out: Path) -> str:
    from protocol.tables import write_csv
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "causes.csv", rows, COLS)
    f2 = lambda v: "n/a" if not math.isfinite(v) else f"{v:+.2f}"    # noqa: E731
    lines = ["### Each suspected cause undone on the same decisions (results/unseen/causes.py)", "",
             "| task | reading | decisions | " + " | ".join(p[2:].replace("_", "–") for p in PAIRS) + " |",
             "|---|---|---|" + "---|" * len(PAIRS)]
    for r in rows:
        lines.append(f"| {r['task']} | {r['reading']} | {r['decisions']} | " + " | ".join(f2(r[p]) for p in PAIRS) + " |")
    lines += ["", "| task | algo | seed | probed decisions | chosen slot never visited | the run repeats the powered run |",
              "|---|---|---|---|---|---|"]
    for f in facts:
        rep = {1: "yes", 0: "no", -1: "not checked"}[f["repeats_powered"]]
        lines.append(f"| {f['task']} | {f['algo']} | {f['seed']} | {f['decisions']} | {f['unseen']:.2f} | {rep} |")
    text = "\n".join(lines) + "\n"
    (out / "causes.md").write_text(text)
    write_csv(out / "causes_runs.csv", facts, ["task", "algo", "seed", "decisions", "unseen", "repeats_powered"])
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--record", action="store_true", help="run the probe runs first (minutes each)")
    ap.add_argument("--task", action="append", choices=list(TASKS), help="with --record: only this task")
    ap.add_argument("--probes", default=str(HERE / "causes"), help="the probe files' folder")
    ap.add_argument("--out", default=str(HERE / "report"), help="where causes.csv and causes.md go")
    ns = ap.parse_args(argv)
    if ns.record:
        import torch
        torch.set_num_threads(1)
        for task in ns.task or TASKS:
            print(record(task, Path(ns.probes)), flush=True)
    rows, facts = table(Path(ns.probes))
    print(write(rows, facts, Path(ns.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
