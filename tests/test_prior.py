"""HP (Sec. III-A): normalisation bounds, weights and drops, the exact log-odds decomposition of
Sec. III-D, and Lemma 2 (Sec. III-C) on a tabular MDP with a misleading prior."""
import numpy as np
import pytest
import torch

from hp_hr.prior import COMPONENTS, HeuristicPrior, RunningNorm, kl_biased_vs_base, prior_weights
from hp_hr.schedules import beta_schedule


def test_decomposition_identity_to_1e6():
    g = torch.Generator().manual_seed(0)
    prior = HeuristicPrior((0.1, 0.2, 0.3, 0.4))
    raw = torch.randn(64, 6, 4, generator=g) * 5 + 2
    hp, h_hat = prior(raw)
    logits = torch.randn(64, 6, generator=g) * 3
    for beta in (0.0, 0.6, 2.5):
        d = prior.decompose(logits, h_hat, beta)
        lg, hp64 = logits.double(), (h_hat.double() @ torch.as_tensor(prior.w))
        lhs = torch.log_softmax(prior.bias_logits(lg, hp64, beta), -1) - torch.log_softmax(lg, -1)
        rhs = d.contrib.sum(-1) - d.log_z[:, None]
        assert torch.allclose(lhs, rhs, atol=1e-6)
        assert torch.allclose(d.log_odds, lhs, atol=1e-6)
        assert torch.allclose(d.contrib.sum(-1).float(), beta * hp, atol=1e-6)


def test_normalised_subscores_within_unit_interval_and_frozen_stats():
    prior = HeuristicPrior()
    raw = torch.randn(100, 5, 4) * 100
    _, h_hat = prior(raw)
    assert h_hat.min() >= -1 and h_hat.max() <= 1
    mean = prior.norm.mean.copy()
    prior.norm.frozen = True
    prior(raw * 3 + 7)
    np.testing.assert_array_equal(prior.norm.mean, mean)


def test_running_norm_matches_numpy():
    rng = np.random.default_rng(0)
    norm = RunningNorm(4)
    chunks = [rng.normal(loc=3, scale=2, size=(n, 4)) for n in (1, 7, 30, 2)]
    for c in chunks:
        norm.update(c)
    allx = np.concatenate(chunks)
    np.testing.assert_allclose(norm.mean, allx.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.var, allx.var(0), rtol=1e-10)


def test_drop_component_renormalises():
    w = prior_weights((0.25, 0.25, 0.25, 0.25), drop="bheda")
    assert w[COMPONENTS.index("bheda")] == 0 and abs(w.sum() - 1) < 1e-12
    np.testing.assert_allclose(w[[0, 1, 3]], 1 / 3)
    with pytest.raises(ValueError, match="unknown component"):
        prior_weights(drop="foo")
    with pytest.raises(ValueError, match="no component"):
        prior_weights(drop=list(COMPONENTS))
    with pytest.raises(ValueError, match="sum to 1"):
        prior_weights((0.5, 0.5, 0.5, 0.5))


def test_beta_zero_leaves_logits_untouched_and_kl_zero():
    logits = torch.randn(3, 4)
    assert HeuristicPrior.bias_logits(logits, torch.ones(3, 4), 0.0) is logits
    assert kl_biased_vs_base(logits, logits).item() == 0.0
    assert kl_biased_vs_base(logits, logits + torch.randn(3, 4)).item() > 0


def _chain_q_learning(anneal: bool) -> np.ndarray:
    """A chain of n states: action 1 moves right (reward 1 on reaching the end, which terminates),
    action 0 moves left and pays 0.01 at once -- tempting, but worth at most 0.2 in total, while
    the far reward is worth gamma^(n-2) > 0.77.  The prior pushes for action 0 in every state.
    Behaviour is Alg. 1 l.5-6 as the DQN loop runs it (``algorithms/dqn.py: select_actions``, called
    here on the table's row): with prob. eps_t a draw from softmax(Q/tau + beta_t HP), else
    argmax(Q + beta_t HP); eps_t decays slowly (GLIE) and beta_t follows ``beta_schedule`` (Lemma 2).
    The update is tabular Q-learning with the target of Alg. 1 l.10 (``td_target``)."""
    from algorithms.dqn import select_actions, td_target
    n, gamma = 6, 0.95
    rng = np.random.default_rng(0)
    Q = np.zeros((n, 2))
    visits = np.zeros((n, 2))
    total, beta0 = 60_000, 3.0
    raw = np.zeros((1, 2, 4))
    raw[0, 0, :], raw[0, 1, :] = 1.0, -1.0                     # the misleading prior
    prior = HeuristicPrior()
    prior.norm.update(np.array([[-1.0] * 4, [1.0] * 4]))
    prior.norm.frozen = True
    hp = prior(torch.as_tensor(raw, dtype=torch.float32), update=False)[0][0].numpy().astype(float)
    assert hp[0] > hp[1]
    s = 0
    for t in range(total):
        beta = beta_schedule(beta0, t, total) if anneal else beta0
        eps = 1.0 / np.sqrt(1.0 + t / 2000.0)
        a = int(select_actions(Q[s][None], hp[None], beta, eps, 1.0, rng)[0][0])
        if a == 1:
            s2, r, done = s + 1, (1.0 if s + 1 == n - 1 else 0.0), s + 1 == n - 1
        else:
            s2, r, done = max(s - 1, 0), 0.01, False
        visits[s, a] += 1
        target = float(td_target(torch.tensor([r]), torch.tensor([float(done)]), torch.as_tensor(Q[s2][None]), gamma)[0])
        Q[s, a] += (target - Q[s, a]) / visits[s, a] ** 0.6
        # exploring starts: restart anywhere on the chain after the end or now and then
        s = int(rng.integers(0, n - 1)) if done or rng.random() < 0.05 else s2
    return Q


def test_lemma2_q_learning_with_misleading_prior_converges_to_optimal_policy():
    Q = _chain_q_learning(anneal=True)
    # the greedy policy of the learned Q moves right in every non-terminal state, despite the prior
    assert (Q[:5].argmax(1) == 1).all(), Q


def test_without_annealing_the_misleading_prior_keeps_q_learning_from_the_optimum():
    """The companion: hold beta at beta0 and the same run ends with a suboptimal greedy policy,
    so the annealing of Sec. III-C is what the convergence above relies on."""
    Q = _chain_q_learning(anneal=False)
    assert not (Q[:5].argmax(1) == 1).all(), Q
