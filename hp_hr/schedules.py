"""Schedules (paper Sec. III-C "Schedules", Sec. IV-D, docs/design.md §3).

All take the current step ``t`` and the run's budget ``total`` (agent steps) and are pure functions.
"""
from __future__ import annotations


def linear(start: float, end: float, t: float, duration: float) -> float:
    """``start`` at t = 0 moving linearly to ``end`` at t = duration, then held at ``end``."""
    if duration <= 0:
        return end
    frac = min(max(t / duration, 0.0), 1.0)
    return start + frac * (end - start)


def beta_schedule(beta0: float, t: float, total: float, anneal_frac: float = 0.35) -> float:
    """beta_t: beta0 for the first (1 - anneal_frac) of the budget, then linear to 0 at the end.

    Sec. III-C anneals over the last 35% of training; Lemma 2 needs beta_t -> 0.
    """
    start = (1.0 - anneal_frac) * total
    if t <= start:
        return float(beta0)
    return float(beta0) * max(0.0, (total - t) / (total - start)) if total > start else 0.0


def epsilon_schedule(t: float, start: float = 1.0, end: float = 0.05, duration: float = 1_000_000) -> float:
    """DQN's epsilon: 1.0 -> 0.05 over 1e6 steps (Sec. IV-D)."""
    return linear(start, end, t, duration)


def tau_schedule(t: float, total: float, start: float = 1.0, end: float = 0.5) -> float:
    """Boltzmann temperature of Alg. 1's exploratory branch: 1.0 -> 0.5 (Sec. IV-D) over the budget.

    The paper gives the end points only; we anneal over the whole budget (README, "Deviations and
    readings": Sec. IV-D, Boltzmann tau 1.0 → 0.5).
    """
    return linear(start, end, t, total)


def rnd_weight_schedule(coef: float, t: float, total: float, anneal_frac: float = 0.25) -> float:
    """RND intrinsic-reward weight: ``coef``, annealed linearly to 0 over the last 25% of the budget."""
    return beta_schedule(coef, t, total, anneal_frac)
