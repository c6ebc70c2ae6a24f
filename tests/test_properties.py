"""Property tests (hypothesis) for the prior and the shaping: random shapes, values and weights,
with the edge cases of one-hot weights, a single action and all sub-scores equal."""
import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hp_hr.potential import phi_increments, shaped_reward
from hp_hr.prior import HeuristicPrior

FAST = settings(max_examples=60, deadline=None, derandomize=True)
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32)


@st.composite
def simplex(draw, k=4):
    if draw(st.booleans()):                                   # edge case: a one-hot weight vector
        w = np.zeros(k)
        w[draw(st.integers(0, k - 1))] = 1.0
        return w
    raw = np.array(draw(st.lists(st.floats(0.0, 1.0), min_size=k, max_size=k))) + 1e-3
    return raw / raw.sum()


@st.composite
def batch(draw):
    b, a = draw(st.integers(1, 5)), draw(st.integers(1, 6))  # a single action included
    raw = draw(arrays(np.float32, (b, a, 4), elements=finite))
    if draw(st.booleans()):                                   # edge case: all sub-scores equal
        raw[:] = raw.flat[0]
    logits = draw(arrays(np.float32, (b, a), elements=st.floats(-20, 20, width=32)))
    return raw, logits


@FAST
@given(batch(), simplex(), st.floats(0.0, 5.0))
def test_decomposition_and_bounds_hold_for_any_input(data, w, beta):
    raw, logits = data
    prior = HeuristicPrior(tuple(w))
    hp, h_hat = prior(torch.as_tensor(raw))
    assert torch.isfinite(hp).all() and h_hat.abs().max() <= 1.0
    assert hp.abs().max() <= 1.0 + 1e-6                       # a convex combination of values in [-1, 1]
    d = prior.decompose(torch.as_tensor(logits), h_hat, beta)
    lg = torch.as_tensor(logits).double()
    lhs = torch.log_softmax(lg + d.contrib.sum(-1), -1) - torch.log_softmax(lg, -1)
    assert torch.allclose(lhs, d.contrib.sum(-1) - d.log_z[:, None], atol=1e-6)
    assert torch.allclose(d.log_odds, lhs, atol=1e-9)
    biased = torch.softmax(prior.bias_logits(lg, hp.double(), beta), -1)
    assert torch.allclose(biased.sum(-1), torch.ones(len(lg), dtype=torch.float64))
    if raw.shape[1] == 1:                                     # one action: the prior cannot change anything
        assert torch.allclose(d.log_odds, torch.zeros_like(d.log_odds), atol=1e-9)


@FAST
@given(st.integers(1, 8), st.integers(1, 5), st.floats(0.0, 1.0), st.floats(-3.0, 3.0), st.data())
def test_shaping_split_sums_to_the_shaping_term(n, j, gamma, lam, data):
    psi_s = data.draw(arrays(np.float64, (n, j), elements=st.floats(0, 1)))
    psi_n = data.draw(arrays(np.float64, (n, j), elements=st.floats(0, 1)))
    term = data.draw(arrays(np.bool_, (n,)))
    alpha = data.draw(simplex(j))
    r = data.draw(arrays(np.float64, (n,), elements=st.floats(-10, 10)))
    phi_s, phi_n = psi_s @ alpha, np.where(term, 0.0, psi_n @ alpha)
    shaped = shaped_reward(r, phi_s, phi_n, gamma, lam)
    inc = phi_increments(psi_s, psi_n, alpha, gamma, lam, term)
    np.testing.assert_allclose(inc.sum(-1), shaped - r, atol=1e-9)
    # bounded potential in [0, 1]: the shaping term is bounded by |lambda| (Sec. III-B)
    assert np.all(np.abs(shaped - r) <= abs(lam) + 1e-12)


@FAST
@given(st.integers(2, 6), st.floats(0.05, 0.99), st.floats(-2.0, 2.0), st.data())
def test_shaped_return_telescopes_along_any_episode(length, gamma, lam, data):
    """The discounted sum of the shaping terms of an episode that terminates is -lambda Phi(s_0):
    the quantity Lemma 1 rests on, for any potential values along the way."""
    phi = data.draw(arrays(np.float64, (length + 1,), elements=st.floats(0, 1)))
    phi_next = phi[1:].copy()
    phi_next[-1] = 0.0                                        # the terminal state's potential
    terms = shaped_reward(np.zeros(length), phi[:-1], phi_next, gamma, lam)
    total = float(np.sum(terms * gamma ** np.arange(length)))
    assert abs(total - (-lam * phi[0])) < 1e-9
