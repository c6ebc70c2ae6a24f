"""HR (Sec. III-B) and Lemma 1 (Sec. III-C): shaping invariance on random tabular MDPs, the need for
a zero terminal potential, the episodic bookkeeping of next_potential, and the per-predicate split."""
import gymnasium as gym
import numpy as np
import pytest

from hp_hr.potential import (PredicateError, PredicateSet, PredicateWrapper, check_simplex, next_potential,
                             phi_increments, shaped_reward)


def value_iteration(P, R, gamma, terminal=None, iters=3000):
    """Q* of a tabular MDP.  P[s, a, s'], R[s, a, s'] (reward of that transition).
    States in ``terminal`` are absorbing with no further reward (the episode has ended)."""
    S, A, _ = P.shape
    cont = np.ones(S) if terminal is None else (~terminal).astype(float)
    Q = np.zeros((S, A))
    for _ in range(iters):
        V = Q.max(axis=1) * cont
        Q_new = (P * (R + gamma * V[None, None, :])).sum(-1)
        if terminal is not None:
            Q_new[terminal] = 0.0
        if np.abs(Q_new - Q).max() < 1e-12:
            break
        Q = Q_new
    return Q


def optimal_sets(Q, tol=1e-7):
    return [frozenset(np.flatnonzero(row >= row.max() - tol)) for row in Q]


def shaped_R(R, phi, gamma, lam, terminal=None, zero_terminal=True):
    S = R.shape[0]
    phi_next = np.broadcast_to(phi[None, None, :], R.shape).copy()
    if terminal is not None and zero_terminal:
        phi_next[:, :, terminal] = 0.0
    phi_s = np.broadcast_to(phi[:, None, None], R.shape)
    return shaped_reward(R, phi_s, phi_next, gamma, lam).reshape(S, -1, S)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("lam", [0.25, 1.0, 5.0, -2.0])
def test_lemma1_random_continuing_mdps(seed, lam):
    rng = np.random.default_rng(seed)
    S, A, gamma = 7, 3, 0.9
    P = rng.dirichlet(np.ones(S) * 0.3, size=(S, A))
    R = rng.normal(size=(S, A, S))
    phi = rng.uniform(-3, 3, size=S)          # any bounded potential
    Q = value_iteration(P, R, gamma)
    Qs = value_iteration(P, shaped_R(R, phi, gamma, lam), gamma)
    assert optimal_sets(Q) == optimal_sets(Qs)
    # and the shaped values differ by exactly -lam * Phi(s) (Ng et al. 1999)
    np.testing.assert_allclose(Qs, Q - lam * phi[:, None], atol=1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_lemma1_episodic_mdps_with_zero_terminal_potential(seed):
    rng = np.random.default_rng(100 + seed)
    S, A, gamma, lam = 8, 3, 0.95, 1.0
    terminal = np.zeros(S, dtype=bool)
    terminal[[6, 7]] = True
    P = rng.dirichlet(np.ones(S) * 0.5, size=(S, A))
    R = rng.normal(size=(S, A, S))
    phi = rng.uniform(0, 1, size=S)
    Q = value_iteration(P, R, gamma, terminal)
    Qs = value_iteration(P, shaped_R(R, phi, gamma, lam, terminal), gamma, terminal)
    live = ~terminal
    assert [s for i, s in enumerate(optimal_sets(Q)) if live[i]] == \
           [s for i, s in enumerate(optimal_sets(Qs)) if live[i]]


def test_invariance_breaks_without_zero_terminal_potential():
    """Two terminal states with different potentials: if the terminal potential is not zeroed, the
    shaped problem prefers the worse exit -- so the zeroing of docs/design.md §2 is necessary."""
    S, A, gamma, lam = 3, 2, 0.99, 1.0
    P = np.zeros((S, A, S))
    P[0, 0, 1] = 1.0            # a0 -> T1 with reward 0.5
    P[0, 1, 2] = 1.0            # a1 -> T2 with reward 0
    P[1, :, 1] = P[2, :, 2] = 1.0
    R = np.zeros((S, A, S))
    R[0, 0, 1] = 0.5
    terminal = np.array([False, True, True])
    phi = np.array([0.0, 0.0, 1.0])
    Q = value_iteration(P, R, gamma, terminal)
    good = value_iteration(P, shaped_R(R, phi, gamma, lam, terminal, zero_terminal=True), gamma, terminal)
    bad = value_iteration(P, shaped_R(R, phi, gamma, lam, terminal, zero_terminal=False), gamma, terminal)
    assert np.argmax(Q[0]) == 0 and np.argmax(good[0]) == 0
    assert np.argmax(bad[0]) == 1


def test_next_potential_terminated_truncated_and_ongoing():
    info = {"phi": np.array([0.1, 0.2, 0.3]), "_phi": np.ones(3, bool),
            "final_info": {"phi": np.array([0.0, 0.7, 0.9]), "_phi": np.array([False, True, True])}}
    terminated = np.array([False, True, False])
    truncated = np.array([False, False, True])
    phi = next_potential(info, terminated, truncated)
    # ongoing: returned obs; terminated: 0 (not the final obs's 0.7); truncated: the final obs's 0.9
    np.testing.assert_allclose(phi, [0.1, 0.0, 0.9])


def test_shaped_reward_lambda_zero_is_identity_bit_for_bit():
    r = np.random.default_rng(0).normal(size=5)
    out = shaped_reward(r, np.ones(5), np.zeros(5), 0.99, 0.0)
    assert out.tobytes() == r.astype(np.float64).tobytes()


def test_phi_increments_sum_to_shaping_term():
    rng = np.random.default_rng(1)
    psi_s, psi_n = rng.uniform(size=(6, 3)), rng.uniform(size=(6, 3))
    alpha = np.array([0.2, 0.5, 0.3])
    term = np.array([0, 1, 0, 0, 1, 0], bool)
    inc = phi_increments(psi_s, psi_n, alpha, 0.99, 0.5, term)
    phi_s, phi_n = psi_s @ alpha, np.where(term, 0.0, psi_n @ alpha)
    np.testing.assert_allclose(inc.sum(-1), shaped_reward(np.zeros(6), phi_s, phi_n, 0.99, 0.5), atol=1e-12)


@pytest.mark.parametrize("bad,msg", [([0.5, 0.6], "sum to 1"), ([1.2, -0.2], ">= 0"), ([1.0], "expected 2")])
def test_simplex_validation(bad, msg):
    with pytest.raises(ValueError, match=msg):
        check_simplex(bad, 2, "--alpha")


class _Count(PredicateSet):
    names = ("a", "b")

    def psi(self, env, obs, info):
        return np.array([0.25, 0.75])


def test_wrapper_reports_phi_and_survives_vector_autoreset():
    fns = [lambda: PredicateWrapper(gym.make("CartPole-v1", max_episode_steps=3), _Count(), [0.5, 0.5])] * 2
    envs = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    _, info = envs.reset(seed=0)
    np.testing.assert_allclose(info["phi"], [0.5, 0.5])
    for _ in range(3):
        _, _, te, tr, info = envs.step(np.array([0, 1]))
    assert tr.all() and "final_info" in info
    np.testing.assert_allclose(next_potential(info, te, tr), [0.5, 0.5])


class _OutOfRange(PredicateSet):
    names = ("fine", "broken")

    def psi(self, env, obs, info):
        return np.array([0.5, 1.5])


def test_predicate_outside_unit_interval_is_named():
    env = PredicateWrapper(gym.make("CartPole-v1"), _OutOfRange())
    with pytest.raises(PredicateError, match=r"broken=1\.5"):
        env.reset(seed=0)
