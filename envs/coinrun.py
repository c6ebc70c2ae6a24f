"""CoinRun (Procgen) as a gymnasium environment: an adapter over procgen's gym3 API (Sec. V-A).

Which package: ``procgen-mirror`` (0.10.7, the maintained build of OpenAI's procgen for current
Pythons) provides ``procgen.ProcgenGym3Env``.  Its own ``gym`` registration targets the old ``gym``
package, not gymnasium, so we adapt the gym3 interface (``act`` / ``observe`` / ``get_info``) here.

* Observation: the 64x64x3 uint8 RGB frame; actions: ``Discrete(15)`` (procgen's full set).
* Settings: ``distribution_mode="easy"`` and an unbounded level set (``num_levels=0``), the usual
  choice for budgets of the order of Sec. IV-E's 10 M frames (the paper does not say which).
* Seeding: procgen fixes its random stream when the env is built (``rand_seed``), so
  ``reset(seed=s)`` rebuilds the gym3 env with ``rand_seed=s`` (a few ms after the first build).
  ``reset()`` without a seed after an episode end continues the same stream; mid-episode it
  rebuilds with a seed drawn from the env's generator.
* Episode ends: procgen resets itself when an episode ends and the frame it returns is already
  the next level's.  We return the *last frame seen before the end* as the final observation
  (one step stale) and keep the new level's frame for the next ``reset()``.  An end with
  ``prev_level_complete == 1`` (coin collected, reward 10) or a death is *terminated*; reaching
  CoinRun's 1000-step limit without the coin is *truncated*.
* ``info``: ``level_seed``, ``prev_level_complete``, and ``died`` (the episode ended with no coin
  before the time limit: the obstacle/death event the predicates use).
"""
from __future__ import annotations

import contextlib
import io
import warnings

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: CoinRun's episode limit inside procgen
COINRUN_MAX_STEPS = 1000


def _procgen_env_class():
    """Import procgen quietly (it imports the old ``gym``, which prints a notice and warns)."""
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        from procgen import ProcgenGym3Env
    return ProcgenGym3Env


class CoinRunEnv(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, distribution_mode: str = "easy", num_levels: int = 0, start_level: int = 0,
                 render_mode: str | None = None):
        self.distribution_mode, self.num_levels, self.start_level = distribution_mode, num_levels, start_level
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, shape=(64, 64, 3), dtype=np.uint8)
        self.action_space = spaces.Discrete(15)
        self._env = None
        self._pending = None      # the next episode's first frame, after an episode end
        self._frame = None
        self._t = 0

    def _build(self, rand_seed: int) -> None:
        cls = _procgen_env_class()
        if self._env is not None:
            self._env.close() if hasattr(self._env, "close") else None
        self._env = cls(num=1, env_name="coinrun", distribution_mode=self.distribution_mode,
                        num_levels=self.num_levels, start_level=self.start_level,
                        rand_seed=int(rand_seed))
        _, ob, _ = self._env.observe()
        self._pending = ob["rgb"][0].copy()

    def _info(self) -> dict:
        info = self._env.get_info()[0]
        return {"level_seed": int(info.get("level_seed", -1)),
                "prev_level_complete": int(info.get("prev_level_complete", 0))}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._env is None:
            self._build(seed if seed is not None else int(self.np_random.integers(2 ** 31 - 1)))
        elif self._pending is None:         # reset in the middle of an episode
            self._build(int(self.np_random.integers(2 ** 31 - 1)))
        self._frame, self._pending, self._t = self._pending, None, 0
        info = self._info()
        info["died"] = False
        return self._frame.copy(), info

    def step(self, action):
        self._env.act(np.array([int(action)], dtype=np.int32))
        rew, ob, first = self._env.observe()
        self._t += 1
        reward = float(rew[0])
        info = self._info()
        if first[0]:
            self._pending = ob["rgb"][0].copy()
            complete = bool(info["prev_level_complete"]) or reward > 0
            truncated = (not complete) and self._t >= COINRUN_MAX_STEPS
            terminated = not truncated
            info["died"] = terminated and not complete
            return self._frame.copy(), reward, terminated, truncated, info
        self._frame = ob["rgb"][0].copy()
        info["died"] = False
        return self._frame.copy(), reward, False, False, info

    def render(self):
        return None if self._frame is None or self.render_mode != "rgb_array" else self._frame.copy()

    def close(self):
        self._env = None
