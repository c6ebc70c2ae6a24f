"""The four raw sub-scores of Sec. III-A, built from what a learner already has (docs/design.md §3 table).

    sama  (risk moderation)       -Var[delta(s,a)] - eta * violation(s,a)
    dana  (near-term progress)     r_hat(s,a) + max(Phi(s') - Phi(s), 0)
    bheda (novelty)                1 / sqrt(N(s,a) + 1) + Var_a' Q(s', a')
    danda (decisive exploitation)  A_hat(s,a) - kappa * Var[delta(s,a)]

Sources, per candidate action:
* ``Var[delta]``, ``N`` and the next-state value spread come from the hashed memory
  (``hp_hr/memory.py``);
* ``violation`` and ``r_hat + max(dPhi, 0)`` come from the task's exact lookahead where it has one
  (Sokoban, MiniGrid: ``info["la_*"]``), otherwise from the memory's observed rates and means;
* ``A_hat`` is supplied by the algorithm where it has one (Q - mean Q for DQN, the critics for SAC);
  an algorithm without a Q function (A2C/PPO) passes ``advantage=None`` and danda reads the memory's
  mean TD error of (s, a), E[delta | s, a] = E[r' + gamma V(s') - V(s) | s, a], which estimates
  Q(s, a) - V(s) under the learner's own critic (README, "What each sub-score uses").

The raw values are returned unnormalised; ``HeuristicPrior`` z-scores and clips them.
eta and kappa are not given in the paper; our defaults (1.0, 0.5) are listed in the README.
"""
from __future__ import annotations

import numpy as np
import torch

from hp_hr.memory import SlotStats


def raw_subscores(stats: SlotStats, advantage: np.ndarray | None, eta: float = 1.0, kappa: float = 0.5,
                  la_reward: np.ndarray | None = None, la_phi: np.ndarray | None = None,
                  la_violation: np.ndarray | None = None, phi_s: np.ndarray | None = None) -> np.ndarray:
    """Raw sub-scores ``[B, A, 4]`` in the order (sama, dana, bheda, danda).

    ``stats`` and ``advantage`` are ``[B, A]``; the ``la_*`` lookahead arrays are ``[B, A]`` and
    ``phi_s`` is ``[B]`` (needed with the lookahead).  Lookahead, where given, replaces the memory's
    estimates of the violation and of the progress.  ``advantage=None``: danda's A_hat is the memory's
    mean TD error of each (s, a) (0 where the slot is empty).
    """
    var_delta = stats.delta_var
    if la_violation is not None:
        violation = la_violation.astype(np.float64)
    else:
        violation = stats.violation
    if la_reward is not None and la_phi is not None:
        progress = la_reward + np.maximum(la_phi - np.asarray(phi_s, dtype=np.float64)[:, None], 0.0)
    else:
        progress = stats.progress
    raw = np.empty(var_delta.shape + (4,))               # filled in place (no np.stack: this runs per step)
    raw[..., 0] = -var_delta - eta * violation              # sama
    raw[..., 1] = progress                                  # dana
    raw[..., 2] = 1.0 / np.sqrt(stats.count + 1.0) + stats.next_qvar    # bheda
    a_hat = stats.delta_mean if advantage is None else np.asarray(advantage, dtype=np.float64)
    raw[..., 3] = a_hat - kappa * var_delta                 # danda
    return raw


def lookahead_from_info(info: dict, n_actions: int, num_envs: int):
    """The per-action lookahead arrays ``(la_reward, la_phi, la_violation)`` of a vector env's info,
    or ``(None, None, None)`` when the task has no exact model."""
    if "la_reward" not in info:
        return None, None, None
    r = np.asarray(info["la_reward"], dtype=np.float64).reshape(num_envs, n_actions)
    p = np.asarray(info["la_phi"], dtype=np.float64).reshape(num_envs, n_actions)
    v = np.asarray(info["la_violation"], dtype=bool).reshape(num_envs, n_actions)
    return r, p, v


def progress_signal(reward: np.ndarray, phi_s: np.ndarray, phi_next: np.ndarray) -> np.ndarray:
    """The quantity the memory averages for dana: r + max(Phi(s') - Phi(s), 0)."""
    return np.asarray(reward, np.float64) + np.maximum(np.asarray(phi_next) - np.asarray(phi_s), 0.0)


def soft_advantage(logits: torch.Tensor) -> torch.Tensor:
    """danda's A_hat from a policy's own logits (A2C/PPO with ``--danda soft``): log pi(a|s) + H(pi(.|s)).

    For a softmax policy log pi(a|s) is the soft advantage (Q(s,a) - V_soft(s)) / temperature; adding
    the entropy centres it, so that E_{a~pi}[A_hat(s, a)] = 0 like a true advantage.  It favours what
    pi already prefers; the default reading (``--danda td``) reads the memory's E[delta | s, a] instead.
    """
    logp = torch.log_softmax(logits, dim=-1)
    entropy = -(logp.exp() * logp).sum(-1, keepdim=True)
    return logp + entropy


def centred_q(q: np.ndarray) -> np.ndarray:
    """DQN's danda input A_hat(s, a) = Q(s, a) - mean_a' Q(s, a'), ``[B, A]`` in Q's precision."""
    return q - np.add.reduce(q, axis=1, keepdims=True) / q.shape[1]
