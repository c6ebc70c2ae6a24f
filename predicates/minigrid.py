"""MiniGrid-DoorKey-8x8 (paper, Sec. V-A) and MiniGrid-DoorKey-5x5 (tests/demos).

Observation.  Sec. V-A gives DoorKey an "RGB-array" observation.  We read that as a picture of the
*whole* grid: minigrid's ``RGBImgObsWrapper`` (tile size 8) followed by ``ImgObsWrapper``, so
8x8 -> 64x64x3 uint8 and 5x5 -> 40x40x3, both large enough for the paper's CNN (Sec. IV-D).
The full view rather than the agent's 7x7 partial view keeps the task Markov in what the
network sees (the key, the door and the goal are always in the picture) and gives the same
image size as CoinRun, so one CNN serves both.

Predicates (Sec. III-B: key possession, door unlocked, Manhattan progress to goal), read from the
grid state in ``env.unwrapped`` (``grid``, ``agent_pos``, ``carrying``):

* ``has_key``      -- 1 while the agent carries the key, and also once the door is unlocked (the
  key subgoal is then achieved for good); 0 otherwise.
* ``door_unlocked`` -- 1 once the door is no longer locked.
* ``progress``     -- Manhattan progress to the *current subgoal*, staged so it never falls when a
  subgoal is reached: stage k = 0 (go to the key), 1 (go to the door), 2 (door open: go to the
  goal); ``progress = (k + 1 - d / d_max) / 3`` with d the agent's Manhattan distance to that
  stage's target and d_max = (width - 2) + (height - 2).

Safety predicate.  DoorKey has no lava and no irreversible failure.  The one clearly harmful act is
*dropping the key while the door is still locked* (it undoes the key subgoal); that is the safety
predicate.  It is a soft one: the agent can pick the key up again.

Lookahead (docs/design.md §3): exact, from the grid state, without copying the env: for each of the
7 actions we work out the forward cell's effect (move, goal reward 1 - 0.9 * (t + 1) / T_max,
pick-up, drop, door toggle) by the rules of ``MiniGridEnv.step``.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from hp_hr.potential import PredicateSet
from predicates.task import DISCRETE_ALGOS, Task

# minigrid's action numbering (minigrid.core.actions.Actions)
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(7)
#: minigrid's DIR_TO_VEC: 0 east, 1 south, 2 west, 3 north, as (dx, dy)
DIR_TO_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _find(u, kind: str):
    """(position, object) of the first grid cell holding an object of ``kind``, or (None, None)."""
    grid = u.grid
    for idx, obj in enumerate(grid.grid):
        if obj is not None and obj.type == kind:
            return (idx % grid.width, idx // grid.width), obj
    return None, None


def doorkey_psi(agent, carrying_key: bool, key_pos, door_pos, door_locked: bool, door_open: bool,
                goal_pos, d_max: int) -> np.ndarray:
    """(has_key, door_unlocked, progress) of a DoorKey state (see the module docstring)."""
    has_key = 1.0 if (carrying_key or not door_locked) else 0.0
    if door_open:
        stage, target = 2, goal_pos
    elif carrying_key or not door_locked:
        stage, target = 1, door_pos
    else:
        stage, target = 0, key_pos
    d = abs(agent[0] - target[0]) + abs(agent[1] - target[1]) if target is not None else d_max
    progress = (stage + 1.0 - min(d, d_max) / d_max) / 3.0
    return np.array([has_key, 0.0 if door_locked else 1.0, progress], dtype=np.float64)


class DoorKeyPredicates(PredicateSet):
    """DoorKey's three psi_j, the drop-the-key safety predicate and the exact lookahead."""

    names = ("has_key", "door_unlocked", "progress")
    has_lookahead = True

    def reset(self, env, obs, info):
        u = env.unwrapped
        self._door_pos, self._door = _find(u, "door")
        self._goal_pos, _ = _find(u, "goal")
        self._d_max = (u.width - 2) + (u.height - 2)
        self._dropped_key = False
        self._carrying = self._carries_key(u)

    @staticmethod
    def _carries_key(u) -> bool:
        return u.carrying is not None and u.carrying.type == "key"

    def _state(self, u):
        key_pos = None if self._carries_key(u) else _find(u, "key")[0]
        return (tuple(int(v) for v in u.agent_pos), self._carries_key(u), key_pos,
                self._door.is_locked, self._door.is_open)

    def _psi_of(self, agent, carrying, key_pos, locked, is_open) -> np.ndarray:
        return doorkey_psi(agent, carrying, key_pos, self._door_pos, locked, is_open, self._goal_pos,
                           self._d_max)

    def psi(self, env, obs, info):
        return self._psi_of(*self._state(env.unwrapped))

    def observe_step(self, env, obs, info, action):
        carrying = self._carries_key(env.unwrapped)
        self._dropped_key = self._carrying and not carrying and self._door.is_locked
        self._carrying = carrying

    def violation(self, env, obs, info, action):
        """True when the last action dropped the key while the door was still locked."""
        return bool(self._dropped_key)

    def lookahead(self, env):
        u = env.unwrapped
        agent, carrying, key_pos, locked, is_open = self._state(u)
        dx, dy = DIR_TO_VEC[u.agent_dir]
        fwd = (agent[0] + dx, agent[1] + dy)
        cell = u.grid.get(*fwd)
        n_act = u.action_space.n
        reward = np.zeros(n_act)
        viol = np.zeros(n_act, dtype=bool)
        psi_next = np.zeros((n_act, len(self.names)))
        for a in range(n_act):
            nxt = [agent, carrying, key_pos, locked, is_open]
            if a == FORWARD:
                if cell is None or cell.can_overlap():
                    nxt[0] = fwd
                if cell is not None and cell.type == "goal":
                    reward[a] = 1.0 - 0.9 * ((u.step_count + 1) / u.max_steps)
            elif a == PICKUP:
                if cell is not None and cell.can_pickup() and u.carrying is None and cell.type == "key":
                    nxt[1], nxt[2] = True, None
            elif a == DROP:
                if cell is None and u.carrying is not None and carrying:
                    nxt[1], nxt[2] = False, fwd
                    viol[a] = locked
            elif a == TOGGLE:
                if cell is not None and cell is self._door:
                    if locked:
                        if carrying and u.carrying.color == cell.color:
                            nxt[3], nxt[4] = False, True
                    else:
                        nxt[4] = not is_open
            psi_next[a] = self._psi_of(*nxt)
        return {"reward": reward, "psi_next": psi_next, "violation": viol}


def make_doorkey(gym_id: str) -> gym.Env:
    """A MiniGrid env (DoorKey, or any other id: see registry.generic_task) with the full-grid RGB
    observation (tile 8: 8 pixels per cell)."""
    import minigrid  # noqa: F401  (registers the MiniGrid ids)
    from minigrid.wrappers import ImgObsWrapper, RGBImgObsWrapper

    return ImgObsWrapper(RGBImgObsWrapper(gym.make(gym_id), tile_size=8))


TASKS = [
    Task(name="MiniGrid-DoorKey-8x8", gym_id="MiniGrid-DoorKey-8x8-v0",
         build=lambda train: make_doorkey("MiniGrid-DoorKey-8x8-v0"),
         domain="grid", action="discrete", network="cnn", budget=3_000_000, eval_every=50_000,
         eval_episodes=20, algos=DISCRETE_ALGOS, predicates=DoorKeyPredicates, max_episode_steps=640,
         note="full-grid RGB 64x64x3 (RGBImgObsWrapper, tile 8); eval episodes (20) our choice",
         paper_pairs=(("a2c", "h-a2c"), ("ppo", "h-ppo"))),
    Task(name="MiniGrid-DoorKey-5x5", gym_id="MiniGrid-DoorKey-5x5-v0",
         build=lambda train: make_doorkey("MiniGrid-DoorKey-5x5-v0"),
         domain="grid", action="discrete", network="cnn", budget=300_000, eval_every=10_000,
         eval_episodes=20, algos=DISCRETE_ALGOS, predicates=DoorKeyPredicates, max_episode_steps=250,
         note="not a paper task: small DoorKey for tests and demos (40x40x3)"),
]
