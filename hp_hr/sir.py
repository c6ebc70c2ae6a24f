"""HP for continuous actions: sampling-importance-resampling over K candidates (docs/design.md §3).

A prior over a continuous action cannot be added to logits.  Draw K candidates a_1..a_K from
pi_theta(.|s) and pick a_k with probability softmax_k(beta_t HP(s, a_k)): the candidates come from
pi_theta, so the importance weights pi'(a)/pi_theta(a) ∝ exp(beta_t HP(s, a)) make the pick a draw
from pi' as K grows (the bias is O(1/K)).  With beta_t = 0 a learner draws one action as its base
algorithm does instead (no resampling at all), so that the H-variant with the hooks off is the base.
"""
from __future__ import annotations

import torch

from hp_hr.prior import kl_biased_vs_base


def sir_select(candidates: torch.Tensor, hp: torch.Tensor, beta: float):
    """Pick a_k with probability softmax_k(beta * HP(s, a_k)); ``candidates [B, K, D]``, ``hp [B, K]``.

    Returns (chosen actions ``[B, D]``, chosen indices ``[B]``, the mean KL of the pick against a
    uniform one, sum_k q_k log(K q_k): how far the prior moved the draw, an estimate of
    KL(pi' || pi_theta)).
    """
    logits = beta * hp
    idx = torch.multinomial(torch.softmax(logits, dim=-1), 1).squeeze(1)
    chosen = candidates[torch.arange(candidates.shape[0], device=candidates.device), idx]
    return chosen, idx, kl_biased_vs_base(torch.zeros_like(logits), logits)
