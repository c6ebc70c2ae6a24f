"""The compiled per-decision path (hp_hr/speed/kernels.py) against the numpy reference: the same bits.

Two hooks with the same seed, one on each path, are fed the same stream of decisions and memory
updates; every output (HP, h_hat), the memory's table and the z-score statistics must agree byte
for byte -- not to a tolerance: a run must compute the same numbers whichever path it takes."""
from types import SimpleNamespace

import numpy as np
import pytest
from gymnasium import spaces

from hp_hr.speed import kernels
from hp_hr.hooks import PriorHook

pytestmark = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")


def pair(obs_space, act_space, weights=(0.1, 0.2, 0.3, 0.4)):
    args = SimpleNamespace(weights_v=weights, eta=1.0, kappa=0.5, seed=3)
    ref = PriorHook(args, obs_space, act_space, compiled=False, memory_size=2 ** 10)
    fast = PriorHook(args, obs_space, act_space, compiled=True, memory_size=2 ** 10)
    assert ref.fast is None and fast.fast is not None
    return ref, fast


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same_state(ref, fast):
    assert same_bits(ref.memory.table, fast.memory.table)
    for name in ("mean", "var", "std"):
        assert same_bits(getattr(ref.prior.norm, name), getattr(fast.prior.norm, name)), name
    assert ref.prior.norm.count == fast.prior.norm.count


def test_discrete_stream_gives_the_same_bits_with_and_without_lookahead_and_advantage():
    rng = np.random.default_rng(0)
    obs_space = spaces.Box(0, 255, (12,), np.uint8)         # uint8: the 1/255 scale of the hash is used
    ref, fast = pair(obs_space, spaces.Discrete(4))
    states = rng.integers(0, 256, size=(6, 12), dtype=np.uint8)    # few states: slots are revisited
    clipped = 0
    for t in range(120):
        b = 1 + t % 3
        obs = states[rng.integers(0, 6, size=b)]
        adv = rng.normal(size=(b, 4)) * 3 if t % 2 else None
        info = None
        if t % 4 == 1:
            info = {"la_reward": rng.normal(size=(b, 4)), "la_phi": rng.random((b, 4)),
                    "la_violation": rng.random((b, 4)) < 0.3}
        phi_s = rng.random(b)
        hp_r, h_r = ref.scores(obs, adv, info, phi_s, numpy=True)
        hp_f, h_f = fast.scores(obs, adv, info, phi_s, numpy=True)
        assert same_bits(hp_r, hp_f) and same_bits(h_r, h_f), t
        clipped += int((np.abs(h_r) == 1.0).sum())
        n = 8                                               # a replay-like batch with repeated keys
        idx = rng.integers(0, 6, size=n)
        args = (states[idx], rng.integers(0, 4, size=n), rng.normal(size=n).astype(np.float32),
                rng.normal(size=n).astype(np.float32), rng.random(n).astype(np.float32),
                rng.random(n).astype(np.float32), rng.random(n) < 0.2,
                rng.random(n).astype(np.float32) if t % 3 else None)
        ref.observe(*args)
        fast.observe(*args)
        assert_same_state(ref, fast)
    # the stream exercised what it claims: revisited slots (variances), clipped z-scores
    assert ref.memory.table[0].max() > 5 and (ref.memory.table[2] > 0).sum() > 10
    assert clipped > 0


def test_tensor_outputs_match_and_frozen_statistics_stay_frozen():
    rng = np.random.default_rng(1)
    ref, fast = pair(spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(2))
    for t in range(30):
        obs = rng.normal(size=(8, 4)).astype(np.float32)
        if t == 20:
            ref.prior.norm.frozen = fast.prior.norm.frozen = True
        hp_r, h_r = ref.scores(obs, None, None, None)
        hp_f, h_f = fast.scores(obs, None, None, None)
        assert same_bits(hp_r.numpy(), hp_f.numpy()) and same_bits(h_r.numpy(), h_f.numpy())
        batch = (obs, rng.integers(0, 2, 8), rng.normal(size=8), rng.normal(size=8), rng.random(8),
                 rng.random(8), np.zeros(8, bool))
        ref.observe(*batch)
        fast.observe(*batch)
        assert_same_state(ref, fast)
    assert ref.prior.norm.count == 20 * 8 * 2       # 20 updates of 16 entries, none after freezing


def test_continuous_candidates_give_the_same_bits():
    rng = np.random.default_rng(2)
    act = spaces.Box(-2.0, 2.0, (3,), np.float32)
    ref, fast = pair(spaces.Box(-10, 10, (5,), np.float32), act)
    anchors = rng.normal(size=(4, 5)).astype(np.float32)
    for t in range(60):
        b, k = 1 + t % 2, 6
        obs = anchors[rng.integers(0, 4, size=b)]
        cand = rng.uniform(-2.2, 2.2, size=(b, k, 3)).astype(np.float32)   # beyond the bounds too: clipped bins
        adv = rng.normal(size=(b, k)).astype(np.float32) if t % 2 else None
        out_r = ref.scores(obs, adv, None, None, candidates=cand, numpy=True)
        out_f = fast.scores(obs, adv, None, None, candidates=cand, numpy=True)
        assert all(same_bits(x, y) for x, y in zip(out_r, out_f)), t
        n = 16
        batch = (anchors[rng.integers(0, 4, size=n)], rng.uniform(-2.2, 2.2, size=(n, 3)).astype(np.float32),
                 rng.normal(size=n), rng.normal(size=n), rng.random(n), rng.random(n), rng.random(n) < 0.5)
        ref.observe(*batch)
        fast.observe(*batch)
        assert_same_state(ref, fast)
    assert ref.memory.table[0].max() > 3


def test_a_rollout_reuses_the_decisions_codes_and_anything_else_is_hashed_afresh(monkeypatch):
    rng = np.random.default_rng(3)
    ref, fast = pair(spaces.Box(0, 255, (7, 7, 3), np.uint8), spaces.Discrete(3))
    assert fast.fast.frames is False                      # 147 bytes: hashed by BLAS, as the reference
    calls = []
    original = fast.fast.projections
    monkeypatch.setattr(fast.fast, "projections", lambda obs, decision: (calls.append(len(obs)) if not decision
                                                                         else None) or original(obs, decision))
    for update in range(4):
        rollout = [rng.integers(0, 256, size=(2, 7, 7, 3), dtype=np.uint8) for _ in range(5)]
        for obs in rollout:
            assert all(same_bits(x, y) for x, y in zip(ref.scores(obs, None, None, None, numpy=True),
                                                       fast.scores(obs, None, None, None, numpy=True)))
        m_obs = np.concatenate(rollout)
        if update == 2:                                   # not the rollout: one frame changed
            m_obs[7, 0, 0, 0] ^= 1
        batch = (m_obs, rng.integers(0, 3, 10), rng.normal(size=10), rng.normal(size=10), rng.random(10),
                 rng.random(10), np.zeros(10, bool))
        calls.clear()
        ref.observe(*batch)
        fast.observe(*batch)
        assert calls == ([10] if update == 2 else []), calls   # re-hashed only when the batch differs
        assert_same_state(ref, fast)


def frames_of(task_name: str, steps: int, n_envs: int = 2):
    """Real frames of ``n_envs`` envs stepping with random actions, ``[steps, n_envs, ...]``."""
    from predicates.registry import get_task
    task = get_task(task_name)
    envs = [task.make_env(with_predicates=False) for _ in range(n_envs)]
    rng = np.random.default_rng(0)
    out = []
    frames = [e.reset(seed=i)[0] for i, e in enumerate(envs)]
    for _ in range(steps):
        out.append(np.stack(frames))
        for i, e in enumerate(envs):
            o, _, term, trunc, _ = e.step(int(rng.integers(e.action_space.n)))
            frames[i] = e.reset()[0] if term or trunc else o
    return np.stack(out)


@pytest.mark.parametrize("task_name", ["Sokoban-7x7", "MiniGrid-DoorKey-5x5"])
def test_frames_get_the_references_codes_from_their_incremental_projections(task_name):
    """Image frames: the compiled path keeps each env's projection in float64 and adds the changed
    pixels; its codes must be the reference's (float32 BLAS) on real frames, at decisions (the
    incremental path, episodes ending and starting) and for a batch hashed afresh."""
    seq = frames_of(task_name, 300)
    obs_space = spaces.Box(0, 255, seq.shape[2:], np.uint8)
    ref, fast = pair(obs_space, spaces.Discrete(5))
    assert fast.fast.frames and int(np.prod(seq.shape[2:])) >= 1024
    for obs in seq:
        assert same_bits(ref.memory.codes(obs), kernels.codes_of(fast.fast.projections(obs, decision=True)))
    ages = fast.fast._frame_state[2]
    assert (ages > 0).all() and ages.max() < 256          # the incremental path ran, and was refreshed
    flat = seq.reshape((-1,) + seq.shape[2:])
    assert same_bits(ref.memory.codes(flat), kernels.codes_of(fast.fast.projections(flat, decision=False)))
    assert len(np.unique(ref.memory.codes(flat))) > 10     # the frames are not all one state


def test_incremental_projection_stays_the_projection_of_the_current_frame():
    """Carried pixel by pixel over hundreds of steps, with episodes restarting, a row's projection
    stays within float32 rounding of the exact projection of the frame it now holds."""
    rng = np.random.default_rng(4)
    ref, fast = pair(spaces.Box(0, 255, (2048,), np.uint8), spaces.Discrete(3))
    proj = fast.memory.proj.astype(np.float64)
    x = rng.integers(0, 256, size=(3, 2048), dtype=np.uint8)
    carried = 0
    for t in range(600):
        y = fast.fast._frame_projections(x)
        exact = x.astype(np.float64) @ proj
        assert np.abs(y - exact).max() <= 1e-5 * np.abs(exact).max(), t
        carried += int((fast.fast._frame_state[2] > 0).sum())
        x = x.copy()
        k = int(rng.integers(0, 40)) if t % 97 else 1500          # a few pixels, or most of the frame
        x[rng.integers(0, 3), rng.integers(0, 2048, size=k)] = rng.integers(0, 256, size=k)
    ages = fast.fast._frame_state[2]
    assert carried > 1000 and ages.max() < 256 and ages.min() >= 0


def test_centred_q_sums_each_row_in_numpys_order():
    """``kernels.centred`` is DQN's A_hat = Q - mean_a Q with numpy's pairwise row sum: the same bits
    as ``subscores.centred_q`` at every row length up to PAIRWISE_MAX (below 8 terms a plain loop,
    above eight interleaved sums), in float32 and float64."""
    from hp_hr.subscores import centred_q
    rng = np.random.default_rng(4)
    for n_act in (*range(1, 20), 31, 64, kernels.PAIRWISE_MAX):
        for dtype in (np.float32, np.float64):
            q = (rng.normal(size=(5, n_act)) * rng.choice([1.0, 40.0, 1e4], size=(5, 1))).astype(dtype)
            assert same_bits(np.asarray(centred_q(q), dtype=np.float64), kernels.centred(q)), (n_act, dtype)
    # a plain left-to-right sum differs from numpy's on 9 terms: the test above can tell them apart
    q = rng.normal(size=(200, 9)).astype(np.float32) * 100
    plain = np.array([[sum(row[1:], row[0])] for row in q], dtype=np.float32)
    assert (plain != np.add.reduce(q, axis=1, keepdims=True)).any()


def test_a_dqn_stream_centres_q_and_zeroes_the_spread_of_absorbing_states_on_both_paths():
    """DQN's calls: ``scores(obs, q, centre=True)`` and ``observe(..., next_qvar, absorbing=t)``.  Both
    paths give the same bits, and the same as the explicit forms they replace (A_hat = Q - mean Q
    passed in; next_qvar * (1 - t) passed in); long rows (beyond PAIRWISE_MAX) are centred by numpy.
    A memory loaded mid-stream (a resumed run) gets its own projections' buffers."""
    rng = np.random.default_rng(6)
    obs_space = spaces.Box(0, 255, (16,), np.uint8)
    for n_act in (6, 9, kernels.PAIRWISE_MAX + 3):
        ref, fast = pair(obs_space, spaces.Discrete(n_act))
        explicit, _ = pair(obs_space, spaces.Discrete(n_act))
        states = rng.integers(0, 256, size=(5, 16), dtype=np.uint8)
        for t in range(40):
            obs = states[rng.integers(0, 5, size=1)]
            q = (rng.normal(size=(1, n_act)) * 20).astype(np.float32)
            out_r = ref.scores(obs, q, None, None, numpy=True, centre=True)
            out_f = fast.scores(obs, q, None, None, numpy=True, centre=True)
            out_e = explicit.scores(obs, q - np.add.reduce(q, axis=1, keepdims=True) / n_act, None, None, numpy=True)
            assert all(same_bits(a, b) and same_bits(a, c) for a, b, c in zip(out_r, out_f, out_e)), (n_act, t)
            n = 12
            idx = rng.integers(0, 5, size=n)
            qvar = rng.random(n).astype(np.float32) * 3
            term = (rng.random(n) < 0.4).astype(np.float32)
            common = (states[idx], rng.integers(0, n_act, size=n), rng.normal(size=n).astype(np.float32),
                      rng.normal(size=n).astype(np.float32), rng.random(n).astype(np.float32),
                      rng.random(n).astype(np.float32), rng.random(n) < 0.2)
            ref.observe(*common, qvar, absorbing=term)
            fast.observe(*common, qvar, absorbing=term)
            explicit.observe(*common, qvar * (1.0 - term))
            assert_same_state(ref, fast)
            assert_same_state(ref, explicit)
            if t == 20:
                fast.memory.load_state_dict(ref.memory.state_dict())     # a new projection array
        assert (ref.memory.table[5] > 0).any()
    # absorbing does zero the spread: without it the memory's bheda input differs
    ref, _ = pair(obs_space, spaces.Discrete(6))
    plain, _ = pair(obs_space, spaces.Discrete(6))
    batch = (states[:4], np.arange(4), np.zeros(4, np.float32), np.zeros(4, np.float32), np.zeros(4, np.float32),
             np.zeros(4, np.float32), np.zeros(4, bool), np.ones(4, np.float32))
    ref.observe(*batch, absorbing=np.array([1, 0, 1, 0], np.float32))
    plain.observe(*batch)
    assert not same_bits(ref.memory.table, plain.memory.table)
