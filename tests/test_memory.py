"""The hashed experience memory of docs/design.md §3 and the sub-score builder."""
import numpy as np

from hp_hr.memory import HashedMemory
from hp_hr.subscores import raw_subscores


def test_counts_means_variances_equal_numpy_on_a_random_stream():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(5, 8))                    # 5 distinct states, re-visited
    mem = HashedMemory(obs_dim=8, bits=24, size=2 ** 16, seed=3)
    log = {}
    for _ in range(40):
        idx = rng.integers(0, 5, size=16)               # duplicates within a batch on purpose
        acts = rng.integers(0, 3, size=16)
        delta, prog, viol, qv = rng.normal(size=16), rng.normal(size=16), rng.random(16) < 0.3, rng.random(16)
        mem.update(states[idx], acts, delta, prog, viol, qv)
        for i, a, d, p, v, q in zip(idx, acts, delta, prog, viol, qv):
            log.setdefault((i, a), []).append((d, p, float(v), q))
    stats = mem.query(states, np.arange(3))
    for (i, a), rows in log.items():
        rows = np.array(rows)
        assert stats.count[i, a] == len(rows)
        np.testing.assert_allclose(stats.delta_mean[i, a], rows[:, 0].mean(), atol=1e-12)
        np.testing.assert_allclose(stats.delta_var[i, a], rows[:, 0].var() if len(rows) > 1 else 0.0, atol=1e-12)
        np.testing.assert_allclose(stats.progress[i, a], rows[:, 1].mean(), atol=1e-12)
        np.testing.assert_allclose(stats.violation[i, a], rows[:, 2].mean(), atol=1e-12)
        np.testing.assert_allclose(stats.next_qvar[i, a], rows[:, 3].mean(), atol=1e-12)


def test_memory_is_bounded_and_draws_no_global_randomness():
    np.random.seed(5)
    before = np.random.random()
    np.random.seed(5)
    mem = HashedMemory(obs_dim=128, size=2 ** 18)
    mem.update(np.zeros((4, 128)), np.arange(4), np.ones(4), np.ones(4), np.zeros(4))
    assert np.random.random() == before
    assert mem.table.nbytes == 6 * 8 * 2 ** 18


def test_continuous_actions_are_binned():
    mem = HashedMemory(obs_dim=3, action_low=[-1, -1], action_high=[1, 1], action_bins=5)
    keys = mem.action_keys(np.array([[-1.0, -1.0], [-0.99, -0.95], [1.0, 1.0], [0.0, 0.0]]))
    assert keys[0] == keys[1] and len(set(keys.tolist())) == 3


def test_similar_states_share_a_code():
    mem = HashedMemory(obs_dim=16, bits=16)
    x = np.random.default_rng(0).normal(size=(1, 16))
    assert mem.codes(x)[0] == mem.codes(x * 2.0)[0]          # sign pattern is scale-free
    assert mem.codes(x)[0] != mem.codes(-x)[0]


def test_raw_subscores_follow_the_design_table():
    mem = HashedMemory(obs_dim=2)
    obs = np.array([[0.3, -0.2]])
    for _ in range(3):
        mem.update(obs, np.array([1]), np.array([2.0]), np.array([0.5]), np.array([1.0]), np.array([0.25]))
    stats = mem.query(obs, np.arange(2))
    adv = np.array([[0.1, -0.1]])
    raw = raw_subscores(stats, adv, eta=2.0, kappa=0.5)
    # action 1: count 3, delta var 0, violation rate 1, progress 0.5, next spread 0.25
    np.testing.assert_allclose(raw[0, 1], [-0.0 - 2.0, 0.5, 1 / np.sqrt(4) + 0.25, -0.1])
    np.testing.assert_allclose(raw[0, 0], [0.0, 0.0, 1.0, 0.1])
    # the lookahead replaces the memory's progress and violation estimates
    raw_la = raw_subscores(stats, adv, 2.0, 0.5, la_reward=np.array([[1.0, 0.0]]),
                           la_phi=np.array([[0.9, 0.1]]), la_violation=np.array([[False, False]]),
                           phi_s=np.array([0.4]))
    np.testing.assert_allclose(raw_la[0, :, 1], [1.0 + 0.5, 0.0])
    np.testing.assert_allclose(raw_la[0, 1, 0], 0.0)
