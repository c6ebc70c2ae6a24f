#!/usr/bin/env python
"""The prior's own cost per call: ``PriorHook.scores`` and ``PriorHook.observe`` at each paper pair's
shapes, the numpy reference against the compiled path (hp_hr/speed/kernels.py), alternating A B A B.

    python bench/prior_path.py                  # every shape below, 5 A/B pairs of 2,000 calls
    python bench/prior_path.py --cases h-dqn-Pong --pairs 9
    python bench/prior_path.py --smoke          # a few calls: checks that the script starts

Nothing else is timed: no env step, no network.  Image tasks replay real frames, recorded once per
case from its env under random actions (one sequence per env: consecutive frames differ in a few
pixels, as in training); RAM bytes and float vectors are drawn from a pool of 64 states, so that
the memory's slots are revisited.  The advantage, the lookahead and the transitions are random
numbers of the learner's shapes.  Times
are CPU seconds of the process (``time.process_time``) per call, median [min, max] over the pairs;
the ratio is compiled / reference per pair.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from types import SimpleNamespace

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from throughput import chosen_cases, median_range, print_machine  # noqa: E402

from hp_hr.speed import kernels  # noqa: E402
from hp_hr.hooks import PriorHook  # noqa: E402

# name -> (task (image tasks: the frames' source), observation shape, dtype, actions (int: discrete A; tuple: continuous D, K candidates),
#          envs per decision, lookahead, advantage given, transitions per observe, decisions per observe)
CASES = {
    "h-dqn-Pong": (None, (128,), np.uint8, 6, 1, False, True, 32, 4),
    "h-ppo-Pong": (None, (128,), np.uint8, 6, 16, False, False, 2048, 128),
    "h-a2c-Sokoban": ("Sokoban-10x10", (40, 40, 4), np.uint8, 5, 8, True, False, 40, 5),
    "h-ppo-Sokoban": ("Sokoban-10x10", (40, 40, 4), np.uint8, 5, 16, True, False, 2048, 128),
    "h-a2c-DoorKey8": ("MiniGrid-DoorKey-8x8", (64, 64, 3), np.uint8, 7, 8, True, False, 40, 5),
    "h-ppo-DoorKey8": ("MiniGrid-DoorKey-8x8", (64, 64, 3), np.uint8, 7, 16, True, False, 2048, 128),
    "h-ppo-CoinRun": ("CoinRun", (64, 64, 3), np.uint8, 15, 16, False, False, 2048, 128),
    "h-ppo-LunarLander": (None, (8,), np.float32, 4, 16, False, False, 2048, 128),
    "h-sac-LunarLanderCont": (None, (8,), np.float32, (2, 16), 1, False, True, 256, 1),
    "h-sac-Bipedal": (None, (24,), np.float32, (4, 16), 1, False, True, 256, 1),
}


_FRAMES: dict = {}


def recorded_frames(task_name: str, n: int, steps: int = 300) -> np.ndarray:
    """``[steps, n, ...]`` frames of n envs of the task under random actions (recorded once)."""
    key = (task_name, n, steps)
    if key not in _FRAMES:
        from predicates.registry import get_task
        task = get_task(task_name)
        envs = [task.make_env(with_predicates=False) for _ in range(n)]
        rng = np.random.default_rng(0)
        cur = [e.reset(seed=i)[0] for i, e in enumerate(envs)]
        seq = []
        for _ in range(steps):
            seq.append(np.stack(cur))
            for i, e in enumerate(envs):
                o, _, term, trunc, _ = e.step(int(rng.integers(e.action_space.n)))
                cur[i] = e.reset()[0] if term or trunc else o
        for e in envs:
            e.close()
        _FRAMES[key] = np.stack(seq)
    return _FRAMES[key]


def build(case: str, compiled: bool, seed: int = 0):
    task, shape, dtype, acts, n, la, adv, batch, per = CASES[case]
    rng = np.random.default_rng(seed)
    if task is not None:
        obs_space = spaces.Box(0, 255, shape, np.uint8)
        pool = recorded_frames(task, n)
    elif dtype == np.uint8:
        obs_space = spaces.Box(0, 255, shape, np.uint8)
        pool = rng.integers(0, 256, size=(64,) + shape, dtype=np.uint8)
    else:
        obs_space = spaces.Box(-np.inf, np.inf, shape, np.float32)
        pool = rng.normal(size=(64,) + shape).astype(np.float32)
    act_space = spaces.Discrete(acts) if isinstance(acts, int) else spaces.Box(-1, 1, (acts[0],), np.float32)
    args = SimpleNamespace(weights_v=(0.25, 0.25, 0.25, 0.25), eta=1.0, kappa=0.5, seed=seed)
    hook = PriorHook(args, obs_space, act_space, compiled=compiled)
    return hook, pool, rng


def time_case(case: str, compiled: bool, calls: int, seed: int = 0) -> tuple[float, float]:
    """(CPU seconds per ``scores`` call, per ``observe`` call) over ``calls`` decisions."""
    task, shape, dtype, acts, n, la, adv, batch, per = CASES[case]
    hook, pool, rng = build(case, compiled, seed)
    discrete = isinstance(acts, int)
    a_n = acts if discrete else acts[1]
    steps = []
    for t in range(calls):
        obs = pool[t % len(pool)] if task is not None else pool[rng.integers(0, len(pool), size=n)]
        info = None
        if la:
            info = {"la_reward": rng.normal(size=(n, a_n)), "la_phi": rng.random((n, a_n)),
                    "la_violation": rng.random((n, a_n)) < 0.1}
        steps.append((obs, rng.normal(size=(n, a_n)) if adv else None, info, rng.random(n),
                      None if discrete else rng.uniform(-1, 1, size=(n, a_n, acts[0])).astype(np.float32)))
    t_scores = t_observe = 0.0
    n_obs = 0
    rollout = []
    for obs, a, info, phi, cand in steps:
        c0 = time.process_time()
        hook.scores(obs, a, info, phi, candidates=cand, numpy=case.startswith("h-dqn"))
        t_scores += time.process_time() - c0
        rollout.append(obs)
        if len(rollout) == per:
            # on-policy learners feed the rollout they acted on; replay learners a random batch
            if per * n == batch:
                m_obs = np.concatenate(rollout)
            else:
                flat = pool.reshape((-1,) + shape)
                m_obs = flat[rng.integers(0, len(flat), size=batch)]
            rollout.clear()
            acts_b = rng.integers(0, acts, size=batch) if discrete else rng.uniform(-1, 1, size=(batch, acts[0]))
            tr = (m_obs, acts_b, rng.normal(size=batch).astype(np.float32), rng.normal(size=batch),
                  rng.random(batch), rng.random(batch), rng.random(batch) < 0.1,
                  rng.random(batch).astype(np.float32) if adv else None)
            c0 = time.process_time()
            hook.observe(*tr)
            t_observe += time.process_time() - c0
            n_obs += 1
    return t_scores / calls, t_observe / max(n_obs, 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    p.add_argument("--pairs", type=int, default=5, help="A/B pairs per case")
    p.add_argument("--calls", type=int, default=2000, help="decisions per timing")
    p.add_argument("--smoke", action="store_true", help="a few calls, one pair: checks the script starts")
    a = p.parse_args(argv)
    names = chosen_cases(p, a.cases, CASES)
    if a.smoke:
        a.pairs, a.calls = 1, 130
    if not kernels.AVAILABLE:
        print("# numba is not installed: only the numpy reference can be timed")
    print_machine("the prior per call: numpy reference vs compiled (hp_hr/speed/kernels.py), alternating A B A B")
    print(f"{'case':<22} {'ref scores us':>13} {'fast scores us':>14} {'ratio':>20} {'ref observe us':>14}"
          f" {'fast observe us':>15} {'ratio':>20}")
    for name in names:
        for compiled in (False, True):              # not timed: compilation, first-call set-up
            time_case(name, compiled and kernels.AVAILABLE, 130)
        ref, fast = [], []
        for pair in range(a.pairs):
            ref.append(time_case(name, False, a.calls, pair))
            fast.append(time_case(name, kernels.AVAILABLE, a.calls, pair))
        ref, fast = np.array(ref) * 1e6, np.array(fast) * 1e6
        r = fast / ref
        print(f"{name:<22} {np.median(ref[:, 0]):>13.1f} {np.median(fast[:, 0]):>14.1f} {median_range(r[:, 0]):>20}"
              f" {np.median(ref[:, 1]):>14.1f} {np.median(fast[:, 1]):>15.1f} {median_range(r[:, 1]):>20}")
        sys.stdout.flush()
    print(f"# load average at the end {[round(x, 2) for x in os.getloadavg()]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
