"""runkeeper/replay.py: the one replay memory of DQN and SAC -- compact storage, the real final
observation at a time limit, never the newest row, discrete and continuous actions, checkpoints."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from predicates.task import Task
from runkeeper.envs import make_vector_env, real_next_obs
from runkeeper.replay import ReplayBuffer


def test_real_final_obs_at_truncation_and_never_the_newest_row():
    space = spaces.Box(0, 255, shape=(1,), dtype=np.uint8)
    rb = ReplayBuffer(8, 1, space, spaces.Discrete(2))
    assert rb.obs.dtype == np.uint8 and rb.actions.dtype == np.int32     # compact storage
    expect_next = {}
    # a stream of 14 steps in a ring of 8: obs t, s' = t+1 unless the episode ended
    for t in range(14):
        term, trunc = t == 7, t in (5, 9)
        real_next = np.array([[200 + t if trunc else (99 if term else t + 1)]], dtype=np.uint8)
        rb.add(np.array([[t]], np.uint8), np.array([t % 2]), np.array([float(t)]), np.array([term]),
               np.array([trunc]), real_next)
        expect_next[t] = None if term else int(real_next[0, 0])
    assert len(rb) == 8 and set(rb.final_obs) == {(9 % 8, 0)}      # t=5's row (and final obs) was overwritten
    b = rb.sample(500, np.random.default_rng(0))
    seen = set()
    for o, no, r, d in zip(b.obs[:, 0], b.next_obs[:, 0], b.rewards, b.terminated):
        t = int(o)
        seen.add(t)
        assert r == float(t) and d == float(t == 7)
        if expect_next[t] is not None:
            assert int(no) == expect_next[t]
    assert seen == set(range(6, 13))                              # 6..13 stored, the newest (13) never sampled


def test_continuous_actions_through_a_vector_env_with_time_limits():
    """SAC's use: float actions; episodes truncated every 5 steps by gymnasium's TimeLimit.  The
    sampled s' of a truncated transition is the real final observation (not the next episode's
    reset observation), terminated stays 0, ongoing transitions chain s'_t == s_{t+1}."""
    task = Task(name="Pendulum5", gym_id="Pendulum-v1", build=lambda train: gym.make("Pendulum-v1", max_episode_steps=5),
                domain="classic", action="continuous", network="mlp", budget=20, eval_every=10,
                eval_episodes=1, algos=("sac",))
    envs = make_vector_env(task, 1, seed=3)
    obs, _ = envs.reset(seed=3)
    rb = ReplayBuffer(20, 1, envs.single_observation_space, envs.single_action_space, extras=("reward",))
    assert rb.actions.shape == (20, 1, 1) and rb.actions.dtype == np.float32
    stream, finals = [], {}
    for t in range(12):
        a = envs.action_space.sample()
        nxt, r, term, trunc, info = envs.step(a)
        done = term | trunc
        rb.add(obs, a, r, term, trunc, real_next_obs(nxt, info, done), reward=r)
        stream.append(obs[0].copy())
        if trunc[0]:
            finals[t] = info["final_obs"][0].copy()
            assert not np.allclose(info["final_obs"][0], nxt[0])
        obs = nxt
    b = rb.sample(400, np.random.default_rng(1))
    for o, no, d in zip(b.obs, b.next_obs, b.terminated):
        t = next(i for i, s in enumerate(stream) if np.array_equal(s, o))
        np.testing.assert_array_equal(no, finals[t] if t in finals else stream[t + 1])
        assert d == 0.0
    np.testing.assert_array_equal(b.rewards, b.extras["reward"])     # no shaping here: r' = r
    envs.close()


def test_state_round_trip_is_compact_and_refuses_another_shape():
    space = spaces.Box(0, 255, shape=(3,), dtype=np.uint8)
    rb = ReplayBuffer(100, 2, space, spaces.Discrete(3), extras=("reward",))
    for t in range(7):
        rb.add(np.full((2, 3), t, np.uint8), np.array([t % 3, t % 3]), np.array([t, -t], np.float32),
               np.array([False, t == 4]), np.array([t == 3, False]), np.full((2, 3), 100 + t, np.uint8),
               reward=np.array([1.0, 2.0]))
    d = rb.state_dict()
    assert d["fields"]["obs"].shape == (7, 2, 3)                     # only the filled rows
    rb2 = ReplayBuffer(100, 2, space, spaces.Discrete(3), extras=("reward",))
    rb2.load_state_dict(d)
    b1, b2 = rb.sample(64, np.random.default_rng(5)), rb2.sample(64, np.random.default_rng(5))
    for x, y in zip(b1[:5], b2[:5]):
        np.testing.assert_array_equal(x, y)
    assert rb2.final_obs.keys() == {(3, 0)} and len(rb2) == len(rb)
    assert rb.checkpoint_bytes(14) < rb.nbytes                        # a short run's checkpoint holds its rows only
    with pytest.raises(ValueError, match="--buffer-size"):
        ReplayBuffer(50, 2, space, spaces.Discrete(3), extras=("reward",)).load_state_dict(d)
