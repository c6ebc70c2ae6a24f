"""HP: the heuristic policy prior (paper Sec. III-A) and its log-odds decomposition (Sec. III-D).

From raw sub-scores ``h[b, a, k]`` (k = sama, dana, bheda, danda; built in ``hp_hr/subscores.py``):

    h_hat_k(s, a) = clip(z_k, -1, 1)     z_k: h_k(s, a) as a running z-score (mean mu_k, std sigma_k)
    HP(s, a)      = sum_k w_k * h_hat_k(s, a)                         w on the simplex
    pi'(. | s)    = pi(. | s) tilted by e^(beta_t HP), renormalised      i.e. logits' = logits + beta_t HP

and the audit identity of Sec. III-D, which ``decompose`` returns term by term:

    log pi'(a|s) - log pi(a|s) = sum_k beta_t w_k h_hat_k(s, a) - log Z_s,
    log Z_s = log sum_a' pi(a'|s) exp(beta_t HP(s, a')).

Everything is vectorised over batch and actions (torch); nothing here draws random numbers except
``sample``, which uses the generator it is given.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from hp_hr.potential import check_simplex

COMPONENTS = ("sama", "dana", "bheda", "danda")


def prior_weights(weights: Sequence[float] = (0.25, 0.25, 0.25, 0.25),
                  drop: str | Sequence[str] | None = None) -> np.ndarray:
    """Validated simplex weights over the four components, optionally with components dropped.

    ``drop`` ("bheda", or a list) sets those w_k to 0 and renormalises the rest (Sec. IV-G,
    component drops).  Dropping every component is an error.
    """
    w = check_simplex(weights, len(COMPONENTS), "--weights")
    if drop:
        names = [drop] if isinstance(drop, str) else list(drop)
        for name in names:
            if name not in COMPONENTS:
                raise ValueError(f"--drop: unknown component {name!r}; choose from {', '.join(COMPONENTS)}")
            w[COMPONENTS.index(name)] = 0.0
        if w.sum() <= 0:
            raise ValueError(f"--drop: dropping {names} leaves no component with positive weight")
        w = w / w.sum()
    return w


class RunningNorm:
    """Per-component running mean and variance (Chan et al.'s parallel update), for the z-scores.

    ``update`` takes a batch ``[..., K]``; every entry counts as one sample of its component.
    ``frozen`` stops updates (e.g. for evaluation or a replayed audit).  The arrays are updated in
    place and ``std`` is kept current, because the prior calls this at every decision.
    """

    def __init__(self, k: int, eps: float = 1e-8):
        self.mean = np.zeros(k, dtype=np.float64)
        self.var = np.ones(k, dtype=np.float64)
        self.count = 0.0
        self.eps = eps
        self.frozen = False
        self._std = np.sqrt(self.var + eps)

    def update(self, x: np.ndarray) -> None:
        if self.frozen:
            return
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.mean.shape[0])
        n = x.shape[0]
        if n == 0:
            return
        b_mean = np.add.reduce(x, axis=0) / n           # the ufunc itself: ndarray.sum adds a Python layer
        dev = x - b_mean
        b_m2 = np.einsum("ij,ij->j", dev, dev)          # n * the batch variance
        tot = self.count + n
        delta = b_mean - self.mean
        # M2 = M2_old + M2_batch + delta^2 n_old n / (n_old + n); var = M2 / (n_old + n)
        self.var *= self.count
        self.var += b_m2 + delta * delta * (self.count * n / tot)
        self.var /= tot
        self.mean += delta * (n / tot)
        self.count = tot
        np.sqrt(self.var + self.eps, out=self._std)

    @property
    def std(self) -> np.ndarray:
        """sqrt(var + eps), per component."""
        return self._std

    def state_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "count": self.count}

    def load_state_dict(self, d: dict) -> None:
        self.mean = np.array(d["mean"], dtype=np.float64)      # copies: update() works in place
        self.var = np.array(d["var"], dtype=np.float64)
        self.count = float(d["count"])
        self._std = np.sqrt(self.var + self.eps)


@dataclass
class Decomposition:
    """The audit trail of one batch of decisions (Sec. III-D)."""

    contrib: torch.Tensor     # [B, A, K]  beta_t * w_k * h_hat_k(s, a)
    log_z: torch.Tensor       # [B]        log sum_a pi(a|s) exp(beta_t HP(s, a))
    log_odds: torch.Tensor    # [B, A]     log pi'(a|s) - log pi(a|s)


class HeuristicPrior:
    """Normalise raw sub-scores, weight them, and bias logits (Sec. III-A)."""

    def __init__(self, weights: Sequence[float] = (0.25, 0.25, 0.25, 0.25),
                 drop: str | Sequence[str] | None = None, clip: float = 1.0):
        self.w = prior_weights(weights, drop)
        self.w_t = torch.as_tensor(self.w, dtype=torch.float32)
        self.clip = clip
        self.norm = RunningNorm(len(COMPONENTS))

    def normalise(self, raw, update: bool = True) -> np.ndarray:
        """h_hat = clip((h - mu) / sigma, -1, 1), float64; ``raw`` is ``[B, A, K]`` (numpy or torch).

        With ``update`` the running statistics first absorb this batch (online z-score).  This runs
        at every decision on arrays of a few dozen numbers, so it stays in numpy: a handful of
        numpy calls cost a few microseconds where the same steps as torch ops cost ten times more.
        """
        x = raw.detach().cpu().numpy() if isinstance(raw, torch.Tensor) else raw
        x = np.asarray(x, dtype=np.float64)
        if update:
            self.norm.update(x)
        h_hat = (x - self.norm.mean) / self.norm.std
        np.maximum(h_hat, -self.clip, out=h_hat)                # clip to [-1, 1] (two ufuncs: np.clip
        return np.minimum(h_hat, self.clip, out=h_hat)          # goes through a slower Python wrapper)

    def score(self, h_hat):
        """HP(s, a) = sum_k w_k h_hat_k(s, a): ``[B, A, K] -> [B, A]`` (numpy or torch)."""
        if isinstance(h_hat, torch.Tensor):
            return h_hat @ self.w_t.to(h_hat.device, h_hat.dtype)
        return h_hat @ self.w

    def __call__(self, raw, update: bool = True, device=None, numpy: bool = False):
        """(HP [B, A], h_hat [B, A, K]) from raw sub-scores, computed in float64: as float32 tensors on
        ``device`` (by default the device of ``raw`` when it is a tensor, else the CPU), or with
        ``numpy`` as the float64 arrays themselves (for a learner that selects actions in numpy)."""
        h_hat = self.normalise(raw, update)
        if numpy:
            return self.score(h_hat), h_hat
        if device is None:
            device = raw.device if isinstance(raw, torch.Tensor) else "cpu"
        hp = torch.from_numpy(self.score(h_hat).astype(np.float32)).to(device)
        return hp, torch.from_numpy(h_hat.astype(np.float32)).to(device)

    @staticmethod
    def bias_logits(logits: torch.Tensor, hp: torch.Tensor, beta: float) -> torch.Tensor:
        """logits + beta_t * HP: the logits of pi' (Sec. III-A).  beta = 0 returns ``logits`` itself."""
        if beta == 0.0:
            return logits
        return logits + beta * hp

    def decompose(self, logits: torch.Tensor, h_hat: torch.Tensor, beta: float) -> Decomposition:
        """Per-component contributions and log Z such that their sum is log pi' - log pi exactly.

        Computed in float64, so the identity holds to ~1e-12 whatever the learner's precision.
        """
        logits, h_hat = logits.double(), h_hat.double()
        contrib = beta * h_hat * self.w_t.to(h_hat.device, torch.float64)
        logp = torch.log_softmax(logits, dim=-1)
        log_z = torch.logsumexp(logp + contrib.sum(-1), dim=-1)
        log_odds = torch.log_softmax(logits + contrib.sum(-1), dim=-1) - logp
        return Decomposition(contrib=contrib, log_z=log_z, log_odds=log_odds)

    def state_dict(self) -> dict:
        return {"w": self.w.tolist(), "norm": self.norm.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.norm.load_state_dict(d["norm"])


def kl_biased_vs_base(logits: torch.Tensor, biased_logits: torch.Tensor) -> torch.Tensor:
    """Mean KL(pi' || pi_theta) over the batch: how off-policy the HP-biased data is (Alg. 2 note)."""
    lp_b = torch.log_softmax(biased_logits, -1)
    lp = torch.log_softmax(logits, -1)
    return (lp_b.exp() * (lp_b - lp)).sum(-1).mean().clamp_min(0.0)   # >= 0; rounding gave -1e-10
