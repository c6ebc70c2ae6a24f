"""hp_hr/sir.py: HP for continuous actions by sampling-importance-resampling over K candidates."""
import math

import torch

from hp_hr.sir import sir_select


def test_the_pick_is_a_candidate_drawn_with_softmax_of_beta_hp():
    torch.manual_seed(0)
    cand = torch.randn(6, 5, 2)
    hp = torch.rand(6, 5) * 2 - 1
    chosen, idx, kl = sir_select(cand, hp, beta=0.6)
    # every chosen action is its row's candidate at the returned index (the audit records that index)
    assert idx.shape == (6,) and all(torch.equal(chosen[b], cand[b, idx[b]]) for b in range(6))
    q = torch.softmax(0.6 * hp, -1)
    assert abs(float(kl) - float((q * torch.log(q * 5)).sum(-1).mean())) < 1e-6    # KL(q || uniform)
    # the frequencies over many draws follow softmax(beta HP)
    torch.manual_seed(1)
    big = hp[:1].expand(20_000, 5)
    _, picks, _ = sir_select(cand[:1].expand(20_000, 5, 2), big, beta=0.6)
    freq = torch.bincount(picks, minlength=5).float() / 20_000
    assert torch.allclose(freq, q[0], atol=0.015)
    _, _, kl0 = sir_select(cand, hp, beta=0.0)
    assert float(kl0) == 0.0                                     # beta 0: a uniform pick, no tilt


def test_sir_approaches_the_tilted_distribution_as_k_grows():
    """1-D toy: pi = N(0, 1), HP(a) = tanh(2a) in [-1, 1], beta = 1.5.  Over 40,000 independent
    draws the Kolmogorov distance between the chosen actions and pi' ∝ pi exp(beta HP) is
    < 0.02 with K = 64 (sampling noise alone is ~0.007 at 95%), and shrinks from K = 2 on; with
    K = 1 the draw is pi itself, which is far (> 0.1) from pi'."""
    beta, n = 1.5, 40_000
    grid = torch.linspace(-6, 6, 24_001, dtype=torch.float64)
    tilted = torch.exp(-0.5 * grid ** 2 + beta * torch.tanh(2 * grid))
    cdf = torch.cumsum(tilted, 0)
    cdf = cdf / cdf[-1]

    def ks(k: int, seed: int) -> float:
        g = torch.Generator().manual_seed(seed)
        cand = torch.randn(n, k, 1, generator=g, dtype=torch.float64)
        torch.manual_seed(seed + 1000)   # sir_select draws from the global stream: a seed unlike g's
        chosen, _, _ = sir_select(cand, torch.tanh(2 * cand[..., 0]), beta)
        x = torch.sort(chosen[:, 0]).values
        model = cdf[torch.searchsorted(grid, x).clamp(max=len(grid) - 1)]
        emp = torch.arange(1, n + 1, dtype=torch.float64) / n
        return float((model - emp).abs().max())

    d1, d2, d8, d64 = ks(1, 0), ks(2, 1), ks(8, 2), ks(64, 3)
    assert d1 > 0.1
    assert d64 < 0.02
    assert d1 > d2 > d8 > d64
    assert math.isfinite(d64)
