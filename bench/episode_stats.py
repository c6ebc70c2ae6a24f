"""What gymnasium's RecordEpisodeStatistics costs against the hand-kept episode counters it replaced.

    python bench/episode_stats.py [--steps 20000] [--pairs 5] [--tasks CartPole-v1,Breakout-RAM]

Per agent step, in CPU seconds of this process (``time.process_time``), pairs alternating A B A B:

* ``env``: one step of the training env exactly as the learners build it (``Task.make_env``: the
  task's wrappers, the statistics, Atari's clip, the predicate wrapper), with and without the
  ``RecordEpisodeStatistics`` layer -- the wrapper's own cost;
* ``track``: ``Run.track``'s bookkeeping per vector step of 16 sub-envs, the former counters (two
  numpy accumulations and a ``logical_or`` every step) against the present reading of the final
  info (a ``logical_or`` every step, the info only where an episode ended); the CSV write is left out
  of both;
* ``train``: a whole training agent step for scale, from a short ``ppo`` run of the same task.

The wrapper's share of a training step is (env with - env without) / train.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402


def env_step_cost(task, steps: int, with_stats: bool) -> float:
    """CPU seconds per step of one training env, with or without the statistics layer."""
    real = gym.wrappers.RecordEpisodeStatistics
    if not with_stats:
        gym.wrappers.RecordEpisodeStatistics = lambda env: env     # what Task.make_env looks up
    try:
        env = task.make_env(train=True)
    finally:
        gym.wrappers.RecordEpisodeStatistics = real
    rng = np.random.default_rng(0)
    actions = rng.integers(env.action_space.n, size=steps)
    env.reset(seed=0)
    t0 = time.process_time()
    for a in actions:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
    cost = (time.process_time() - t0) / steps
    env.close()
    return cost


def track_cost(steps: int, old: bool, n: int = 16) -> float:
    """CPU seconds per vector step of Run.track's bookkeeping (no CSV write)."""
    rng = np.random.default_rng(1)
    rewards = rng.normal(size=(steps, n))
    term = rng.random((steps, n)) < 0.02                  # episodes of ~50 steps
    trunc = np.zeros((steps, n), dtype=bool)
    rows = []
    ep_ret, ep_len = np.zeros(n), np.zeros(n, dtype=np.int64)
    t0 = time.process_time()
    for t in range(steps):
        if old:
            r = np.asarray(rewards[t], dtype=np.float64)
            ep_ret += r
            ep_len += 1
            done = np.logical_or(term[t], trunc[t])
            for i in np.nonzero(done)[0]:
                rows.append((ep_ret[i], ep_len[i]))
                ep_ret[i], ep_len[i] = 0.0, 0
        else:
            done = np.logical_or(term[t], trunc[t])
            if done.any():
                stats = {"r": rewards[t], "l": np.full(n, 50)}   # stands for info["final_info"]["episode"]
                for i in np.nonzero(done)[0]:
                    rows.append((float(stats["r"][i]), int(stats["l"][i])))
    return (time.process_time() - t0) / steps


def train_step_cost(name: str, steps: int) -> float:
    """CPU seconds per agent step of a short ppo run (evaluation excluded: one episode, rarely)."""
    import tempfile

    import run as entry
    with tempfile.TemporaryDirectory() as out:
        t0 = time.process_time()
        entry.main(["--algo", "ppo", "--env", name, "--total-steps", str(steps), "--eval-every", str(10 ** 9),
                    "--eval-episodes", "1", "--out", out, "--quiet", "--checkpoint-every", "0"])
        return (time.process_time() - t0) / steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--pairs", type=int, default=5)
    p.add_argument("--tasks", default="CartPole-v1,Breakout-RAM")
    ns = p.parse_args(argv)
    from predicates.registry import get_task
    print(f"{'task':<14} {'env without':>12} {'env with':>10} {'wrapper':>9} {'train step':>11} {'share':>7}")
    for name in ns.tasks.split(","):
        task = get_task(name)
        without, with_ = [], []
        for _ in range(ns.pairs):
            with_.append(env_step_cost(task, ns.steps, True))
            without.append(env_step_cost(task, ns.steps, False))
        diffs = [a - b for a, b in zip(with_, without)]
        train = train_step_cost(name, 4096)
        d = statistics.median(diffs)
        print(f"{name:<14} {statistics.median(without) * 1e6:10.2f}us {statistics.median(with_) * 1e6:8.2f}us "
              f"{d * 1e6:7.2f}us {train * 1e6:9.1f}us {100 * d / train:6.2f}%   "
              f"(wrapper per pair: {', '.join(f'{x * 1e6:.2f}' for x in diffs)} us)")
    old, new = [], []
    for _ in range(ns.pairs):
        old.append(track_cost(ns.steps, True))
        new.append(track_cost(ns.steps, False))
    print(f"Run.track per vector step of 16 envs: counters {statistics.median(old) * 1e6:.2f} us, "
          f"final info {statistics.median(new) * 1e6:.2f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
