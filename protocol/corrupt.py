"""The robustness stress test of Sec. VIII-A: a seeded fraction of a task's predicates corrupted.

How exactly (the paper says only "randomly corrupting 25% of HP predicates"):

* For a task with J named predicates, ``n = max(1, floor(frac * J + 0.5))`` of them are chosen
  without replacement by ``numpy.random.default_rng(seed)`` (the run's seed, so each seed corrupts
  its own subset; the chosen names are in ``CorruptedPredicates.corrupted``).  With J = 2 that is
  1 predicate (50%), with J = 4 it is 1 (25%), with J = 8 it is 2.
* Each chosen psi_j is *inverted*: psi_j(s) -> 1 - psi_j(s), in the current state and in the
  lookahead's predicted successor states alike.  The corrupted predicate still lies in [0, 1] and
  is still a function of the state, so Phi stays a potential and Lemma 1 (policy invariance) still
  holds -- the corruption misleads the shaping and the progress sub-score (dana) without breaking
  the theory, which is what a mis-specified heuristic does.
* Safety predicates (``violation``) and the lookahead reward are left as they are: they are the
  environment's facts, not heuristics.

``Delta_robust = (metric_corrupt - metric_clean) / |metric_clean| * 100%`` is computed by report.py
for runs tagged ``corrupt<pct>`` (``--ablation stress``).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from hp_hr.potential import PredicateSet


def n_corrupted(n_predicates: int, frac: float) -> int:
    if n_predicates == 0 or frac <= 0:
        return 0
    return min(n_predicates, max(1, int(np.floor(frac * n_predicates + 0.5))))


class CorruptedPredicates(PredicateSet):
    """Wraps a task's ``PredicateSet``; inverts the psi_j chosen by the seed (see module doc)."""

    def __init__(self, inner: PredicateSet, frac: float, seed: int):
        self.inner = inner
        self.names = tuple(inner.names)
        self.has_lookahead = inner.has_lookahead
        rng = np.random.default_rng(seed)
        k = n_corrupted(len(self.names), frac)
        self.mask = np.zeros(len(self.names), dtype=bool)
        if k:
            self.mask[rng.choice(len(self.names), size=k, replace=False)] = True
        self.corrupted = tuple(n for n, m in zip(self.names, self.mask) if m)

    def _flip(self, psi: np.ndarray) -> np.ndarray:
        psi = np.array(psi, dtype=np.float64, copy=True)
        psi[..., self.mask] = 1.0 - psi[..., self.mask]
        return psi

    def reset(self, env, obs, info):
        return self.inner.reset(env, obs, info)

    def observe_step(self, env, obs, info, action):
        return self.inner.observe_step(env, obs, info, action)

    def psi(self, env, obs, info):
        return self._flip(self.inner.psi(env, obs, info))

    def violation(self, env, obs, info, action):
        return self.inner.violation(env, obs, info, action)

    def lookahead(self, env):
        la = self.inner.lookahead(env)
        if la is None:
            return None
        return {**la, "psi_next": self._flip(la["psi_next"])}


def corrupt_predicates(pred_factory: Callable[[], PredicateSet], frac: float, seed: int) -> Callable[[], PredicateSet]:
    """A factory like ``Task.predicates`` whose sets are corrupted (same subset for every env)."""
    if not 0.0 <= frac <= 1.0:
        raise ValueError(f"--corrupt: expected a fraction in [0, 1], got {frac}")

    def factory() -> PredicateSet:
        return CorruptedPredicates(pred_factory(), frac, seed)

    return factory
