"""The powered study's sample size (results/powered/PLAN.md), computed from the small study's spreads.

    python results/powered/plan.py            # prints the table that PLAN.md quotes

For each pair the alternative is the paper's median cut in steps-to-80% (29.4%, Table 2 of the
paper) applied to the small study's base mean: delta = 0.294 * mean(base). The test is the report's
two-sided Welch t-test on steps-to-80% (protocol.stats.welch_p) at Holm's first step over the
family of three pairs, alpha = 0.05 / 3. Its power at n seeds per method is that of Welch's
statistic under the alternative: a noncentral t with the Welch-Satterthwaite degrees of freedom
and noncentrality delta / sqrt(s_b^2 / n + s_h^2 / n), with s_b and s_h the two arms' standard
deviations in the small study (results/small/report/per_run.csv), taken as the truth. n is the
least number of seeds per method whose power reaches 0.80.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from scipy import stats

HERE = Path(__file__).resolve().parent
PER_RUN = HERE.parent / "small" / "report" / "per_run.csv"

PAPER_CUT = 0.294          # the paper's median steps-to-80% reduction (29.4%)
FAMILY = 3                 # Holm over the three pairs; its first step tests at alpha / 3
ALPHA = 0.05
POWER = 0.80
# (task, base, H-variant), in the order the study runs them
PAIRS = (("CartPole-v1", "dqn", "h-dqn"), ("MiniGrid-DoorKey-5x5", "ppo", "h-ppo"),
         ("LunarLander-v2", "ppo", "h-ppo"))
SEED_START = 1000          # seeds 1000, 1001, ...: above the paper's largest (999), so none of its ten


def welch_power(delta: float, sb: float, sh: float, n: int, alpha: float) -> float:
    """Power of the two-sided Welch t-test with n seeds per arm against a true mean difference delta."""
    vb, vh = sb * sb / n, sh * sh / n
    df = (vb + vh) ** 2 / (vb * vb / (n - 1) + vh * vh / (n - 1))
    ncp = delta / math.sqrt(vb + vh)
    crit = stats.t.ppf(1 - alpha / 2, df)
    return float(stats.nct.sf(crit, df, ncp) + stats.nct.cdf(-crit, df, ncp))


def seeds_needed(delta: float, sb: float, sh: float, alpha: float, power: float = POWER) -> int:
    n = 2
    while welch_power(delta, sb, sh, n, alpha) < power:
        n += 1
    return n


def small_study() -> dict:
    rows = list(csv.DictReader(PER_RUN.open()))
    out = {}
    for task, base, h in PAIRS:
        arms = {}
        for m in (base, h):
            x = np.array([float(r["steps_to_80"]) for r in rows if r["task"] == task and r["method"] == m])
            arms[m] = x
        thr = {float(r["threshold"]) for r in rows if r["task"] == task and r["method"] in (base, h)}
        assert len(thr) == 1, (task, thr)
        budget = {int(r["budget"]) for r in rows if r["task"] == task and r["method"] in (base, h)}
        out[task] = {"base": base, "h": h, "threshold": thr.pop(), "budget": budget.pop(),
                     "n_small": len(arms[base]),
                     "mean_b": float(arms[base].mean()), "sd_b": float(arms[base].std(ddof=1)),
                     "mean_h": float(arms[h].mean()), "sd_h": float(arms[h].std(ddof=1))}
    return out


def plan() -> list[dict]:
    alpha = ALPHA / FAMILY
    rows, start = [], SEED_START
    for task, s in small_study().items():
        delta = PAPER_CUT * s["mean_b"]
        n = seeds_needed(delta, s["sd_b"], s["sd_h"], alpha)
        rows.append({"task": task, "pair": f"{s['base']}→{s['h']}", "threshold": s["threshold"],
                     "budget": s["budget"], "mean_base": s["mean_b"], "sd_base": s["sd_b"], "sd_h": s["sd_h"],
                     "delta": delta, "n": n, "power_at_n": welch_power(delta, s["sd_b"], s["sd_h"], n, alpha),
                     "power_at_10": welch_power(delta, s["sd_b"], s["sd_h"], s["n_small"], alpha),
                     "seeds": (start, start + n - 1)})
    return rows


if __name__ == "__main__":
    print(f"alpha per test {ALPHA / FAMILY:.4f} (Holm's first step over {FAMILY}), power {POWER}, "
          f"cut {PAPER_CUT:.1%} of the small study's base mean")
    print("| task | pair | mark | budget | base mean | base sd | H sd | delta | seeds per method | "
          "power at n | power at 10 | seeds |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in plan():
        print(f"| {r['task']} | {r['pair']} | {r['threshold']:.3f} | {r['budget']} | {r['mean_base']:.0f} | "
              f"{r['sd_base']:.0f} | {r['sd_h']:.0f} | {r['delta']:.0f} | {r['n']} | {r['power_at_n']:.3f} | "
              f"{r['power_at_10']:.3f} | {r['seeds'][0]}-{r['seeds'][1]} |")
