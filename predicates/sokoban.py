"""Sokoban-10x10 (paper, Sec. V-A) and Sokoban-7x7 (tests/demos): predicates, safety and lookahead.

The environment is our own (``envs/sokoban.py``); its state -- walls, goals, boxes, player -- is
read from ``env.unwrapped``.  Sec. III-B names, for the grid/planning family, the fraction of boxes
on goals, a corner-trap detector and Manhattan progress; here they are:

* ``boxes_on_goals`` = (boxes standing on a goal) / (number of boxes);
* ``box_progress``   = 1 - (sum over boxes of the Manhattan distance to the nearest goal) /
  (boxes x (2 * (size - 3))), the largest such distance inside the border, clipped to [0, 1];
* ``no_corner_trap`` = fraction of boxes that are *not* in a dead corner off a goal (a non-goal
  cell with a wall above or below and a wall left or right: such a box can never move again).

Safety predicate: the last move pushed a box into a dead corner off a goal (irreversible).

Lookahead (docs/design.md §3, source 1): for each of the 5 actions the env's exact model
(``SokobanEnv.simulate``) gives the next reward, the psi of the successor and whether the move
traps a box -- five calls of a pure function of a few cells, no env copy.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from hp_hr.potential import PredicateSet
from predicates.task import DISCRETE_ALGOS, Task


def sokoban_psi(walls: np.ndarray, goals: np.ndarray, boxes, size: int) -> np.ndarray:
    """(boxes_on_goals, box_progress, no_corner_trap) of a board (see the module docstring).

    Plain Python over the few boxes and goals: this runs 6 times per step (state + lookahead)."""
    from envs.sokoban import is_dead_corner

    goal_cells = _goal_cells(goals)
    n = len(boxes)
    on = dist = trapped = 0
    for b in boxes:
        on += bool(goals[b])
        dist += min(abs(b[0] - g[0]) + abs(b[1] - g[1]) for g in goal_cells)
        trapped += is_dead_corner(walls, goals, b)
    progress = max(0.0, 1.0 - dist / (n * 2 * (size - 3)))
    return np.array([on / n, progress, 1.0 - trapped / n], dtype=np.float64)


def _goal_cells(goals: np.ndarray) -> tuple:
    """The goal cells of a (read-only, per-level) goal mask, cached on the array's identity."""
    key = id(goals)
    hit = _GOAL_CACHE.get(key)
    if hit is None or hit[0] is not goals:
        hit = (goals, tuple((int(r), int(c)) for r, c in np.argwhere(goals)))
        if len(_GOAL_CACHE) > 4096:
            _GOAL_CACHE.clear()
        _GOAL_CACHE[key] = hit
    return hit[1]


_GOAL_CACHE: dict = {}


class SokobanPredicates(PredicateSet):
    """Sokoban's three psi_j, the dead-corner safety predicate and the exact lookahead."""

    names = ("boxes_on_goals", "box_progress", "no_corner_trap")
    has_lookahead = True

    def psi(self, env, obs, info):
        u = env.unwrapped
        return sokoban_psi(u.walls, u.goals, u.boxes, u.size)

    def reset(self, env, obs, info):
        self._boxes = env.unwrapped.boxes
        self._trapped_now = False

    def observe_step(self, env, obs, info, action):
        """Remember whether the box moved by this step landed in a dead corner off a goal."""
        from envs.sokoban import is_dead_corner

        u = env.unwrapped
        landed = u.boxes - self._boxes          # the cell a pushed box moved to (empty: no push)
        self._trapped_now = any(is_dead_corner(u.walls, u.goals, b) for b in landed)
        self._boxes = u.boxes

    def violation(self, env, obs, info, action):
        """True when the last action pushed a box into a dead corner off a goal."""
        return bool(self._trapped_now)

    def lookahead(self, env):
        from envs.sokoban import is_dead_corner

        u = env.unwrapped
        n_act = u.action_space.n
        reward = np.zeros(n_act)
        psi_next = np.zeros((n_act, len(self.names)))
        viol = np.zeros(n_act, dtype=bool)
        for a in range(n_act):
            out = u.simulate(a)
            reward[a] = out.reward
            psi_next[a] = sokoban_psi(u.walls, u.goals, out.boxes, u.size)
            viol[a] = out.pushed_to is not None and is_dead_corner(u.walls, u.goals, out.pushed_to)
        return {"reward": reward, "psi_next": psi_next, "violation": viol}


def make_sokoban(gym_id: str) -> gym.Env:
    import envs  # noqa: F401  (registers the Sokoban ids)

    return gym.make(gym_id)


TASKS = [
    Task(name="Sokoban-10x10", gym_id="Sokoban-10x10-v0", build=lambda train: make_sokoban("Sokoban-10x10-v0"),
         domain="grid", action="discrete", network="cnn", budget=3_000_000, eval_every=50_000,
         eval_episodes=20, algos=DISCRETE_ALGOS, predicates=SokobanPredicates,
         max_episode_steps=120,
         note="our own env (envs/sokoban.py): 3 boxes, 120 steps, reverse-play levels; "
              "eval episodes (20) our choice, the paper gives none",
         paper_pairs=(("a2c", "h-a2c"), ("ppo", "h-ppo"))),
    Task(name="Sokoban-7x7", gym_id="Sokoban-7x7-v0", build=lambda train: make_sokoban("Sokoban-7x7-v0"),
         domain="grid", action="discrete", network="cnn", budget=300_000, eval_every=10_000,
         eval_episodes=20, algos=DISCRETE_ALGOS, predicates=SokobanPredicates,
         max_episode_steps=60, note="not a paper task: small Sokoban (2 boxes) for tests and demos"),
]
