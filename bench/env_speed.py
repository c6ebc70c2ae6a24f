#!/usr/bin/env python
"""Env steps per second of every task with and without the predicate probe (issue 3's measure).

    python bench/env_speed.py                 # all registered tasks, 2,000 random steps per try
    python bench/env_speed.py --smoke         # a few steps each: checks the script starts
    python bench/env_speed.py --tasks Pong-RAM,Sokoban-10x10 --steps 5000 --pairs 5

Plain and probed envs alternate A B A B on the same seed and actions, so drift in the machine's
speed cancels; the ratio probed/plain time is printed as median and range over the pairs.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from predicates.registry import all_tasks, get_task  # noqa: E402


def time_env(task, probed: bool, steps: int, seed: int = 0) -> float:
    env = task.make_env(train=True, with_predicates=probed)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    dt = time.perf_counter() - t0
    env.close()
    return dt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", default="", help="comma-separated task names (default: all registered)")
    p.add_argument("--steps", type=int, default=2000, help="random steps per timing")
    p.add_argument("--pairs", type=int, default=3, help="A/B pairs per task")
    p.add_argument("--smoke", action="store_true", help="tiny run that only checks the script works")
    a = p.parse_args()
    if a.smoke:
        a.steps, a.pairs = 20, 1
    names = [n for n in a.tasks.split(",") if n] or list(all_tasks())
    print(f"{'task':<26} {'plain steps/s':>14} {'probed steps/s':>15} {'overhead % (median [min, max])':>32}")
    for name in names:
        task = get_task(name)
        plain, probed = [], []
        for _ in range(a.pairs):
            plain.append(time_env(task, False, a.steps))
            probed.append(time_env(task, True, a.steps))
        ratios = np.array(probed) / np.array(plain) - 1.0
        print(f"{name:<26} {a.steps / np.median(plain):>14,.0f} {a.steps / np.median(probed):>15,.0f} "
              f"{100 * np.median(ratios):>12.1f} [{100 * ratios.min():.1f}, {100 * ratios.max():.1f}]"
              + ("  (incl. lookahead)" if task.has_lookahead else ""))


if __name__ == "__main__":
    main()
