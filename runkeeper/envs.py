"""Vector envs with same-step autoreset, so no final observation is ever lost (docs/design.md §2).

With ``AutoresetMode.SAME_STEP`` an env whose episode ended returns the *next* episode's first
observation at once, and puts the real final observation in ``info["final_obs"]``.  Learners that
bootstrap at time limits read it through ``real_next_obs``.
"""
from __future__ import annotations

from typing import Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from hp_hr.potential import final_info_field  # noqa: F401  (re-exported for learners)


def make_vector_env(task, num_envs: int, seed: int, train: bool = True,
                    alpha: Sequence[float] | None = None, with_predicates: bool = True) -> gym.vector.VectorEnv:
    """``num_envs`` copies of the task in one process (SyncVectorEnv beats Async on 2 cores).

    Sub-env i is seeded with ``seed + i`` at the first reset, which the caller makes with
    ``envs.reset(seed=seed)``; the action space is seeded too.
    """
    fns = [lambda: task.make_env(train=train, alpha=alpha, with_predicates=with_predicates)
           for _ in range(num_envs)]
    envs = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    envs.action_space.seed(seed)
    return envs


def real_next_obs(next_obs: np.ndarray, info: dict, done: np.ndarray) -> np.ndarray:
    """The true s' of each transition: ``next_obs`` except where an episode ended, where it is the
    final observation from ``info["final_obs"]`` (a copy; ``next_obs`` is not modified)."""
    done = np.asarray(done, dtype=bool)
    if not done.any() or "final_obs" not in info:
        return next_obs
    out = np.array(next_obs, copy=True)
    for i in np.nonzero(done & np.asarray(info["_final_obs"], dtype=bool))[0]:
        out[i] = info["final_obs"][i]
    return out


def action_names(env: gym.Env) -> list[str]:
    """Readable names of a discrete env's actions, for the audit trail: the env's own
    ``get_action_meanings()`` (ALE, our Sokoban), MiniGrid's ``actions`` enum, else the numbers."""
    base = env.unwrapped
    n = int(env.action_space.n)
    if hasattr(base, "get_action_meanings"):
        return [str(a) for a in base.get_action_meanings()][:n]
    actions = getattr(base, "actions", None)
    if actions is not None and hasattr(actions, "__members__"):
        by_value = {int(m.value): name for name, m in actions.__members__.items()}
        return [by_value.get(i, str(i)) for i in range(n)]
    return [str(a) for a in range(n)]


def obs_tensor(obs: np.ndarray, device) -> torch.Tensor:
    """Observations as a tensor: uint8 stays uint8 (the encoder scales it), the rest float32."""
    obs = np.asarray(obs)
    return torch.as_tensor(obs if obs.dtype == np.uint8 else obs.astype(np.float32), device=device)


def env_action(action: torch.Tensor, action_space: spaces.Space) -> np.ndarray:
    """What the env receives: discrete indices, or Gaussian samples clipped to the action bounds."""
    a = action.cpu().numpy()
    if isinstance(action_space, spaces.Box):
        return np.clip(a, action_space.low, action_space.high).astype(action_space.dtype)
    return a
