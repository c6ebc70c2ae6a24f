#!/usr/bin/env python
"""Learning parity with Stable-Baselines3: final evaluation returns at the same budget (issue 8, item 3).

    python bench/parity.py                        # CartPole-v1 (PPO, DQN, A2C), Pendulum-v1 (SAC), 3 seeds
    python bench/parity.py --cases ppo-CartPole --seeds 0,7,13,21,42
    python bench/parity.py --long                 # adds PPO on LunarLander-v3 (the paper's LunarLander-v2)
    python bench/parity.py --smoke                # tiny budgets: checks that the script starts

Both sides train with the same hyperparameters (SB3's are built from our resolved ``Args`` by
bench/throughput.py: ``sb3_model``), envs and budget; then both final policies are evaluated the
same way: ``--episodes`` deterministic episodes (greedy / mean action, native reward, no prior, no
shaping) on the task's evaluation env, one episode per env seeded ``seed + 10,000 + i`` -- exactly
our ``Run.evaluate``, which gives our figure (the last row of evals.csv).  Printed per case: each
seed's return, mean +- std over seeds for each side, and whether ours lies within SB3's spread
(min..max over seeds) or above it.

Where our defaults are scaled for Atari (DQN: epsilon over 1e6 steps, target copy every 1e4 steps,
5e5 replay), the CartPole case sets CartPole-sized values on *both* sides (listed in CASES).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

os.environ.setdefault("OMP_NUM_THREADS", "1")      # before numpy loads its BLAS: one thread
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from throughput import our_run_args, print_machine, run_ours, run_sb3  # noqa: E402

# name -> (algorithm, task, budget, our flags; SB3 gets the same values through the resolved Args)
CASES = {
    "ppo-CartPole": ("ppo", "CartPole-v1", 49_152, []),               # 24 updates of 2048
    "dqn-CartPole": ("dqn", "CartPole-v1", 30_000, ["--buffer-size", "30000", "--learning-starts", "1000",
                                                     "--target-update", "500", "--epsilon-steps", "15000"]),
    "a2c-CartPole": ("a2c", "CartPole-v1", 50_000, []),
    "sac-Pendulum": ("sac", "Pendulum-v1", 8_000, ["--learning-starts", "1000"]),
}
# Diagnostics, not in the default list: name them with --cases.  dqn-CartPole-uniform makes our
# exploratory branch (Alg. 1 l.5, softmax(Q/tau)) all but uniform with tau = 1e6, i.e. SB3's
# epsilon branch; if it closes the gap of dqn-CartPole, the gap is that rule of the paper's.
DIAGNOSTIC = {"dqn-CartPole-uniform": ("dqn", "CartPole-v1", 30_000, [*CASES["dqn-CartPole"][3], "--tau-start", "1e6",
                                                                     "--tau-end", "1e6"])}
LONG = {"ppo-LunarLander": ("ppo", "LunarLander-v2", 1_001_472, [])}   # LunarLander-v3 in gymnasium 1.x
SMOKE = {"ppo": (256, ["--num-envs", "4", "--steps-per-update", "128"]), "dqn": (300, ["--learning-starts", "100"]), "a2c": (400, []),
         "sac": (200, ["--learning-starts", "100"])}


def evaluate_sb3(model, task, seed: int, episodes: int) -> float:
    """SB3's final policy, evaluated as our ``Run.evaluate`` does (same envs, seeds, native reward)."""
    import gymnasium as gym
    from runkeeper.runlog import EVAL_SEED_OFFSET
    envs = gym.vector.SyncVectorEnv([lambda: task.make_env(train=False, with_predicates=False)
                                     for _ in range(episodes)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs, _ = envs.reset(seed=seed + EVAL_SEED_OFFSET)
    returns = np.zeros(episodes)
    running = np.ones(episodes, dtype=bool)
    while running.any():
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, _ = envs.step(action)
        returns += np.where(running, reward, 0.0)
        running &= ~np.logical_or(terminated, truncated)
    envs.close()
    return float(returns.mean())


def our_final_return(summary: dict) -> float:
    """The last row of evals.csv: the final policy's evaluation (step = budget)."""
    with open(os.path.join(summary["run_dir"], "evals.csv")) as fh:
        rows = [line.strip().split(",") for line in fh if line.strip()]
    header, last = rows[0], rows[-1]
    return float(last[header.index("return_mean")])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join([*CASES, *DIAGNOSTIC, *LONG])}")
    p.add_argument("--seeds", default="0,7,13", help="comma-separated seeds (the protocol's first three)")
    p.add_argument("--episodes", type=int, default=10, help="deterministic evaluation episodes per final policy")
    p.add_argument("--long", action="store_true", help="also PPO on LunarLander-v3 (about 1e6 steps: hours here)")
    p.add_argument("--json", default="", help="also write the figures to this JSON file")
    p.add_argument("--smoke", action="store_true", help="tiny budgets, one seed: checks the script starts")
    a = p.parse_args(argv)
    table = {**CASES, **DIAGNOSTIC, **LONG}
    names = [c for c in a.cases.split(",") if c] + (list(LONG) if a.long else [])
    for c in names:
        if c not in table:
            p.error(f"--cases: unknown case {c!r}; choose from {', '.join(table)}")
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    episodes = a.episodes
    if a.smoke:
        seeds, episodes = seeds[:1], 2
    m = print_machine("learning parity: final evaluation return, ours vs Stable-Baselines3, same budget")
    print(f"{'case':<16} {'steps':>9} {'ours per seed':>28} {'SB3 per seed':>28} {'ours mean+-std':>15}"
          f" {'SB3 mean+-std':>15}  verdict")
    results = {"machine": m, "episodes": episodes, "seeds": seeds, "cases": {}}
    with tempfile.TemporaryDirectory(prefix="hphr-parity-") as out:
        for name in names:
            algo, env, steps, extra = table[name]
            if a.smoke:
                steps, extra = SMOKE[algo]
            extra = [*extra, "--eval-episodes", str(episodes)]
            ours, sb3 = [], []
            for seed in seeds:                               # alternate the two sides seed by seed
                o = run_ours(algo, env, seed, steps, extra, out)
                ours.append(our_final_return(o["summary"]))
                _, args, task = our_run_args(algo, env, seed, steps, extra, out)
                s = run_sb3(algo, args, task, seed, steps)
                sb3.append(evaluate_sb3(s["model"], task, seed, episodes))
            o_arr, s_arr = np.array(ours), np.array(sb3)
            verdict = ("above SB3's spread" if o_arr.mean() > s_arr.max() else
                       "within SB3's spread" if o_arr.mean() >= s_arr.min() else "BELOW SB3's spread")
            fmt = lambda v: " ".join(f"{x:8.1f}" for x in v)   # noqa: E731
            print(f"{name:<16} {steps:>9,} {fmt(ours):>28} {fmt(sb3):>28} "
                  f"{o_arr.mean():>7.1f}+-{o_arr.std():<6.1f} {s_arr.mean():>7.1f}+-{s_arr.std():<6.1f}  {verdict}")
            sys.stdout.flush()
            results["cases"][name] = {"steps": steps, "flags": extra, "ours": ours, "sb3": sb3, "verdict": verdict}
    print(f"# load average at the end {[round(x, 2) for x in os.getloadavg()]}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
