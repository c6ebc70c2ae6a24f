"""Peak memory of DQN's replay at the paper's 5e5 transitions on Pong-RAM (Sec. IV-D).

    python bench/dqn_replay_memory.py            # prints bytes per transition, array total, RSS growth

The buffer of algorithms/dqn.py is filled completely (every page touched, as after 5e5 steps), with
and without the four extra fields the HP hook needs, and compared with the naive layout
(float32 obs and next_obs arrays).  Truncated transitions add one 128-byte final observation each,
which is negligible (one per 27,000-step episode at most).
"""
from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from gymnasium import spaces  # noqa: E402

from runkeeper.replay import ReplayBuffer  # noqa: E402
from predicates.registry import get_task  # noqa: E402


def rss_mb(field: str = "VmRSS") -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main(capacity: int = 500_000) -> None:
    env = get_task("Pong-RAM").make_env(train=True)
    space = env.observation_space
    env.close()
    print(f"Pong-RAM observation space: {space.shape} {space.dtype}; capacity {capacity:,}")
    for extras in ((), ("reward", "phi_s", "phi_next", "violation")):
        before = rss_mb()
        rb = ReplayBuffer(capacity, 1, space, spaces.Discrete(6), extras=extras)
        for a in (rb.obs, rb.actions, rb.rewards, rb.terminated, rb.truncated, *rb.extras.values()):
            a.fill(1)                                             # touch every page
        grown = rss_mb() - before
        label = "h-dqn (with HP extras)" if extras else "dqn"
        print(f"{label:<24} arrays {rb.nbytes / 2**20:7.1f} MiB  ({rb.nbytes / capacity:.0f} B/transition);"
              f" RSS growth {grown:7.1f} MiB")
        del rb
    naive = capacity * int(np.prod(space.shape)) * 4 * 2
    print(f"{'naive float32 obs+next':<24} arrays {naive / 2**20:7.1f} MiB (obs arrays alone)")
    print(f"process peak RSS (VmHWM) {rss_mb('VmHWM'):.1f} MiB")


if __name__ == "__main__":
    main()
