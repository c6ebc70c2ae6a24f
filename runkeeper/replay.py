"""The replay memory D of the off-policy learners (DQN's Alg. 1 l.9-10, SAC's l.9-10), one class for both.

Layout: ``rows`` x ``num_envs`` transitions, one stream per sub-env.  Observations are stored once, in
their own dtype (uint8 for Atari RAM and images): the successor of row i is row i+1 of the same
stream, so no next-observation array is kept.  Where an episode ended that row holds the next
episode's first observation instead: a *terminated* transition never reads it (the target has
1 - terminated = 0), and a *truncated* one reads its real final observation from a small side table
that holds only the truncated transitions still in the buffer.  On Pong-RAM 5e5 transitions take
about 70 MB instead of ~490 MB (bench/dqn_replay_memory.py).

``extras`` names per-transition float fields some learners keep beside (s, a, r', s', terminated):
the HP memory's inputs (native reward, Phi(s), Phi(s'), the violation flag).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from gymnasium import spaces


class Batch(NamedTuple):
    obs: np.ndarray          # s                                 [B, *obs]
    actions: np.ndarray      # a                                 [B] (discrete) or [B, D]
    rewards: np.ndarray      # r' (shaped)                       [B]
    next_obs: np.ndarray     # the real s' (final obs at a time limit)  [B, *obs]
    terminated: np.ndarray   # 1.0 where s' is absorbing         [B]
    extras: dict             # the ``extras`` fields             {name: [B]}


#: the float fields the H-variants keep beside each transition (DQN's and SAC's ``extras``)
HP_EXTRAS = ("reward", "phi_s", "phi_next", "violation")


def replay_bytes(capacity: int, num_envs: int, obs_space: spaces.Box, action_space: spaces.Space,
                 total_steps: int, extras: int = len(HP_EXTRAS)) -> int:
    """The bytes a ``ReplayBuffer`` fills in a run of ``total_steps``, without allocating it: its
    arrays' rows (at most those the budget reaches), with ``extras`` float fields per transition."""
    rows = max(2, math.ceil(capacity / num_envs))
    rows = min(rows, math.ceil(total_steps / num_envs) + 1)
    obs = int(np.prod(obs_space.shape)) * np.dtype(obs_space.dtype).itemsize
    act = 4 if isinstance(action_space, spaces.Discrete) else int(np.prod(action_space.shape)) * 4
    return rows * num_envs * (obs + act + 4 + 1 + 1 + 4 * extras)


class ReplayBuffer:
    """A ring buffer of ``capacity`` transitions from ``num_envs`` streams (see the module docstring)."""

    FIELDS = ("obs", "actions", "rewards", "terminated", "truncated")

    def __init__(self, capacity: int, num_envs: int, obs_space: spaces.Box, action_space: spaces.Space,
                 extras: tuple[str, ...] = ()):
        self.rows = max(2, math.ceil(capacity / num_envs))
        self.n = num_envs
        self.obs = np.zeros((self.rows, num_envs) + obs_space.shape, dtype=obs_space.dtype)
        discrete = isinstance(action_space, spaces.Discrete)
        self.actions = np.zeros((self.rows, num_envs) + (() if discrete else action_space.shape),
                                dtype=np.int32 if discrete else np.float32)
        self.rewards = np.zeros((self.rows, num_envs), dtype=np.float32)
        self.terminated = np.zeros((self.rows, num_envs), dtype=bool)
        self.truncated = np.zeros((self.rows, num_envs), dtype=bool)
        self.extras = {k: np.zeros((self.rows, num_envs), dtype=np.float32) for k in extras}
        self.final_obs: dict[tuple[int, int], np.ndarray] = {}   # (row, env) -> real s' at truncation
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return (self.rows if self.full else self.pos) * self.n

    def _arrays(self) -> list[np.ndarray]:
        return [self.obs, self.actions, self.rewards, self.terminated, self.truncated, *self.extras.values()]

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self._arrays()) + sum(o.nbytes for o in self.final_obs.values()))

    def checkpoint_bytes(self, total_steps: int) -> int:
        """What a checkpoint of this buffer can take in a run of ``total_steps`` (the filled rows only)."""
        per_row = sum(a.nbytes for a in self._arrays()) / self.rows
        return int(per_row * min(self.rows, math.ceil(total_steps / self.n) + 1))

    def add(self, obs, actions, rewards, terminated, truncated, real_next, **extras) -> None:
        """One vector step: (s, a, r', terminated, truncated) per sub-env and the real s' of each."""
        p = self.pos
        for e in range(self.n):                                  # forget overwritten final observations
            self.final_obs.pop((p, e), None)
        self.obs[p] = obs
        self.actions[p] = actions
        self.rewards[p] = rewards
        self.terminated[p] = terminated
        self.truncated[p] = truncated
        for k, v in extras.items():
            self.extras[k][p] = v
        for e in np.nonzero(np.asarray(truncated) & ~np.asarray(terminated))[0]:
            self.final_obs[(p, int(e))] = np.array(real_next[e], copy=True)
        self.pos = (p + 1) % self.rows
        self.full = self.full or self.pos == 0

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """Uniform over stored transitions whose successor is known: all but the newest row, whose
        s' (row pos) is not written yet."""
        filled = self.rows if self.full else self.pos
        start = self.pos if self.full else 0                     # the oldest row
        rows = (start + rng.integers(0, filled - 1, size=batch_size)) % self.rows
        envs = rng.integers(0, self.n, size=batch_size)
        next_obs = self.obs[(rows + 1) % self.rows, envs].copy()
        trunc = self.truncated[rows, envs] & ~self.terminated[rows, envs]
        for i in np.nonzero(trunc)[0]:                           # rare: time limits only
            next_obs[i] = self.final_obs[(int(rows[i]), int(envs[i]))]
        return Batch(obs=self.obs[rows, envs], actions=self.actions[rows, envs],
                     rewards=self.rewards[rows, envs], next_obs=next_obs,
                     terminated=self.terminated[rows, envs].astype(np.float32),
                     extras={k: v[rows, envs] for k, v in self.extras.items()})

    def state_dict(self) -> dict:
        """For a checkpoint: the filled rows only (a young run's checkpoint stays small)."""
        k = self.rows if self.full else self.pos
        return {"rows": self.rows, "n": self.n, "pos": self.pos, "full": self.full,
                "fields": {f: getattr(self, f)[:k] for f in self.FIELDS},
                "extras": {f: v[:k] for f, v in self.extras.items()}, "final_obs": dict(self.final_obs)}

    def load_state_dict(self, d: dict) -> None:
        if (d["rows"], d["n"], set(d["extras"])) != (self.rows, self.n, set(self.extras)):
            raise ValueError("the checkpoint's replay buffer has another shape; were --buffer-size or --num-envs changed?")
        for f, v in d["fields"].items():
            getattr(self, f)[:len(v)] = v
        for f, v in d["extras"].items():
            self.extras[f][:len(v)] = v
        self.final_obs, self.pos, self.full = dict(d["final_obs"]), d["pos"], d["full"]
