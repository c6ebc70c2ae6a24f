"""The on-policy rollout of the actor-critics (Alg. 2 l.3-7), one copy for A2C, PPO and RND-PPO.

``gae`` (Alg. 2 l.7) and ``td_errors`` are used by all three; ``Rollout``, the ``[T, N]`` storage of
one rollout with its time-limit bootstrap and the HP memory's inputs, by A2C and PPO (RND-PPO keeps
two value heads and every real s', and builds its own).  A time limit is not a terminal state
(docs/design.md §2): the TD error bootstraps V(real final observation), and only the GAE trace stops
at the episode boundary.
"""
from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces

from hp_hr.potential import final_info_field
from runkeeper.envs import env_action, obs_tensor, real_next_obs


def td_errors(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
              gamma: float) -> torch.Tensor:
    """delta_t = r_t + gamma V(s_{t+1}) (1 - terminated_t) - V(s_t), elementwise; ``next_values[t]`` is
    V of the *real* s_{t+1} (the final observation where an episode ended)."""
    return rewards + gamma * next_values * (1.0 - terminated.float()) - values


def gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor, terminated: torch.Tensor,
        truncated: torch.Tensor, gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over a ``[T, N]`` rollout; returns (advantages A, returns G).

        delta_t = r_t + gamma V(s_{t+1}) (1 - terminated_t) - V(s_t)                   (``td_errors``)
        A_t     = delta_t + gamma gae_lambda (1 - done_t) A_{t+1},   done = terminated or truncated
        G_t     = A_t + V(s_t)

    A truncated step keeps its bootstrap in delta_t; only the trace stops there.
    """
    deltas = td_errors(rewards, values, next_values, terminated, gamma)
    not_done = 1.0 - torch.logical_or(terminated.bool(), truncated.bool()).float()
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        last = deltas[t] + gamma * gae_lambda * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


class Rollout:
    """One rollout of ``T`` steps from ``n`` envs, as ``[T, n, ...]`` tensors on ``device``: s (``obs``),
    a (``act``), log pi_theta(a|s) (``logp``), V(s) (``val``), r' (``rew``), ``term`` and ``trunc``, and
    ``nextv``, V(real final observation) where a time limit cut the episode.  With ``memory`` it also
    keeps, per step, what the HP memory needs besides the TD errors: s, the env's action, the native
    r, Phi(s), Phi(s') and the violation flag."""

    def __init__(self, T: int, n: int, obs_space: spaces.Space, act_space: spaces.Space, device,
                 memory: bool = False):
        self.device, self.act_space = device, act_space
        self.obs = torch.zeros((T, n) + obs_space.shape, device=device,
                               dtype=torch.uint8 if obs_space.dtype == np.uint8 else torch.float32)
        discrete = isinstance(act_space, spaces.Discrete)
        self.act = torch.zeros((T, n) + act_space.shape, dtype=torch.long if discrete else torch.float32, device=device)
        self.logp, self.val, self.rew, self.nextv = (torch.zeros((T, n), device=device) for _ in range(4))
        self.term, self.trunc = (torch.zeros((T, n), dtype=torch.bool, device=device) for _ in range(2))
        self.memory_in: list | None = [] if memory else None

    def store(self, t: int, obs_t, action, logp, value, r_shaped, terminated, truncated, next_obs, info, agent) -> None:
        """Row ``t``: (s, a, log pi_theta(a|s), V(s), r', terminated, truncated), ``logp`` None where the
        learner does not keep it (A2C); at a time limit the target bootstraps V(real final
        observation), computed here with ``agent.value``."""
        self.obs[t], self.act[t], self.val[t] = obs_t, action, value
        if logp is not None:
            self.logp[t] = logp
        self.rew[t] = torch.as_tensor(r_shaped, dtype=torch.float32, device=self.device)
        self.term[t] = torch.as_tensor(terminated, device=self.device)
        self.trunc[t] = torch.as_tensor(truncated, device=self.device)
        if truncated.any():
            final = real_next_obs(next_obs, info, np.logical_or(terminated, truncated))[truncated]
            with torch.no_grad():
                self.nextv[t, torch.as_tensor(truncated, device=self.device)] = agent.value(obs_tensor(final, self.device))

    def remember(self, obs, action, reward, phi_s, phi_next, info, terminated, truncated) -> None:
        """The HP memory's inputs of one step besides delta: s, the action the env received, the native
        r, Phi(s), Phi(s') and the violation flag of the real s'."""
        done = np.logical_or(terminated, truncated)
        self.memory_in.append((obs, env_action(action, self.act_space), reward, phi_s, phi_next,
                               final_info_field(info, "violation", done)))

    def next_values(self, last_v: torch.Tensor) -> torch.Tensor:
        """V of the real s_{t+1} of every row: V(real final observation) at a time limit, else the next
        row's V(s) (``last_v``, V of the observation after the last row, for the last one)."""
        return torch.where(self.trunc, self.nextv, torch.cat([self.val[1:], last_v[None]]))

    def memory_batch(self, delta: torch.Tensor) -> tuple:
        """The arguments of ``PriorHook.observe`` for the whole rollout, in step order, with the TD errors
        ``delta [T, n]``; the per-step inputs are then cleared for the next rollout."""
        obs, act, rew, phi, phi_next, viol = (np.concatenate(col) for col in zip(*self.memory_in))
        self.memory_in.clear()
        return obs, act, delta.reshape(-1).cpu().numpy(), rew, phi, phi_next, viol
