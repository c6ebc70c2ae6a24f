"""The danda measurement of README "Deviations and readings" (A2C/PPO danda): h-ppo with danda's
A_hat read from the memory's mean TD error (``--danda td``) against the policy's own soft advantage
(``--danda soft``), five paper seeds each, beside plain PPO, on MiniGrid-DoorKey-5x5 (150k steps) and
CartPole-v1 (50k steps).  The runs are in results/danda/{td,soft}/ (config.json, evals.csv,
summary.json each); this prints the table the README quotes:

    python results/danda/analyse.py

Endpoints as in protocol/endpoints.py: the threshold s0 + 80% of the gain of PPO's seed-mean
curve, steps to it by interpolation (the budget where never crossed), the final score (mean of the
last five evaluations); p-values from Welch's t-test (scipy).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy import stats

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

from protocol import endpoints as ep  # noqa: E402


def runs(root: Path, task: str, method: str) -> list:
    return [ep.load_run(d) for d in sorted((root / task / method).glob("seed*"))]


def main() -> int:
    for task in ("MiniGrid-DoorKey-5x5", "CartPole-v1"):
        base = runs(HERE / "td", task, "ppo")
        thr = ep.baseline_threshold(base)
        print(f"{task}: PPO's threshold {thr.value:.3f} (s0 {thr.s0:.3f}, plateau {thr.plateau:.3f})")
        print(f"  {'method':18s} {'n':>2s} {'steps to 80% (median, mean)':>30s} {'final (mean ± sd)':>20s}")
        table = {"ppo": base, "h-ppo --danda td": runs(HERE / "td", task, "h-ppo"),
                 "h-ppo --danda soft": runs(HERE / "soft", task, "h-ppo")}
        cols = {}
        for name, rs in table.items():
            s80 = np.array([ep.steps_to_threshold(r.steps, r.returns, thr.value, r.budget)[0] for r in rs])
            fin = np.array([ep.final_score(r.returns) for r in rs])
            cols[name] = (s80, fin)
            print(f"  {name:18s} {len(rs):2d} {np.median(s80):>17,.0f} {np.mean(s80):>12,.0f} "
                  f"{fin.mean():>12.3f} ± {fin.std(ddof=1):.3f}")
        for a, b in (("h-ppo --danda td", "h-ppo --danda soft"), ("h-ppo --danda td", "ppo"),
                     ("h-ppo --danda soft", "ppo")):
            p_s = stats.ttest_ind(cols[a][0], cols[b][0], equal_var=False).pvalue
            p_f = stats.ttest_ind(cols[a][1], cols[b][1], equal_var=False).pvalue
            print(f"  Welch p, {a} vs {b}: steps {p_s:.3f}, final {p_f:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
