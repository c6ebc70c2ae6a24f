"""CoinRun (Procgen, Sec. V-A): predicates from the pixels and the episode.

Procgen exposes almost no state, so the predicates read the 64x64 RGB frame (Sec. III-B asks for
the normalised distance to the coin and an obstacle-violation predicate):

* **Coin rule.** A pixel is *coin* when R > 200, G > 160 and B < 90 (the gold coin sprite; the
  CoinRun backgrounds, walls, crates and agent contain no such pixel -- checked on real frames
  by ``tests/test_tasks.py``).  The coin is *visible* when at least 2 pixels pass.
* **Agent anchor.** The camera follows the agent, which therefore stays at a fixed place in the
  frame; we measured it as the coin's centroid on the last frame before collection: (x, y) =
  (32, 39.5), within 2 pixels, over many levels.

Predicates:

* ``coin_visible``   -- 1 when the coin is in view, else 0;
* ``coin_proximity`` -- 1 - (distance from the agent anchor to the coin centroid) / hypot(32, 40)
  when the coin is visible (clipped to [0, 1]), 0 when it is not.

Safety predicate: the agent *died* -- the episode ended before the time limit without the coin
(a saw, an enemy or a pit: the obstacles of CoinRun).  No lookahead (no model).

Protocol (Sec. IV-E / V-C): 10 M frames; procgen has no frame-skip, so 10 M agent steps;
evaluation every 200 k frames, 20 episodes (the count is our choice, as for Atari).
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from hp_hr.potential import PredicateSet
from predicates.task import DISCRETE_ALGOS, Task

AGENT_XY = (32.0, 39.5)
COIN_MIN_PIXELS = 2
_MAX_DIST = math.hypot(32.0, 40.0)


def coin_mask(frame: np.ndarray) -> np.ndarray:
    """Boolean [64, 64] mask of the pixels that pass the coin colour rule."""
    f = frame.astype(np.int16)
    return (f[..., 0] > 200) & (f[..., 1] > 160) & (f[..., 2] < 90)


def coin_psi(frame: np.ndarray) -> np.ndarray:
    """(coin_visible, coin_proximity) of one frame."""
    ys, xs = np.nonzero(coin_mask(frame))
    if len(xs) < COIN_MIN_PIXELS:
        return np.zeros(2)
    d = math.hypot(float(xs.mean()) - AGENT_XY[0], float(ys.mean()) - AGENT_XY[1])
    return np.array([1.0, float(np.clip(1.0 - d / _MAX_DIST, 0.0, 1.0))])


class CoinRunPredicates(PredicateSet):
    """CoinRun's two pixel predicates and the death safety predicate (see the module docstring)."""

    names = ("coin_visible", "coin_proximity")

    def psi(self, env, obs, info):
        return coin_psi(obs)

    def violation(self, env, obs, info, action):
        return bool(info.get("died", False))


def make_coinrun(train: bool) -> gym.Env:
    """The CoinRun adapter (procgen is imported only here, on first build); CoinRun ends its own
    episodes at 1000 steps, so no ``TimeLimit`` is added."""
    import envs  # noqa: F401  (registers ProcgenCoinRun-v0)

    return gym.make("ProcgenCoinRun-v0")


TASKS = [
    Task(name="CoinRun", gym_id="ProcgenCoinRun-v0", build=make_coinrun, domain="procgen",
         action="discrete", network="cnn", budget=10_000_000, eval_every=200_000, eval_episodes=20,
         algos=DISCRETE_ALGOS, predicates=CoinRunPredicates, max_episode_steps=1000,
         note="procgen-mirror 0.10.7 via our gymnasium adapter (envs/coinrun.py); easy mode, "
              "unbounded levels; eval episodes (20) our choice",
         paper_pairs=(("ppo", "h-ppo"),)),
]
