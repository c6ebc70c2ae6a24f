"""GAE with the time-limit bootstrap, by hand and on a real vector env: ``runkeeper.rollout.gae``,
the one copy A2C, PPO and RND-PPO call, and the real rollouts of A2C and PPO that feed it."""
import gymnasium as gym
import numpy as np
import pytest
import torch

from algorithms import a2c, ppo, rnd_ppo
from runkeeper.cli import resolve
from runkeeper.envs import real_next_obs
from runkeeper.rollout import gae, td_errors
from predicates.task import DISCRETE_ALGOS, Task


def t(x):
    return torch.tensor(x, dtype=torch.float32)[:, None]        # [T] -> [T, N=1]


def test_every_actor_critic_calls_the_one_gae():
    assert ppo.gae is gae and a2c.gae is gae and rnd_ppo.gae is gae


def test_gae_matches_hand_computation():
    # T = 4, gamma 0.9, lambda 0.8 (gamma * lambda = 0.72); a time limit at t = 1, a termination at t = 3
    rewards, values = t([1, 0, 2, 1]), t([0.5, 0.4, 0.3, 0.2])
    next_values = t([0.4, 7.0, 0.2, 0.6])       # 7.0: V of the real final observation at the time limit
    terminated, truncated = t([0, 0, 0, 1]).bool(), t([0, 1, 0, 0]).bool()
    adv, ret = gae(rewards, values, next_values, terminated, truncated, 0.9, 0.8)
    # deltas: 1+.9*.4-.5 = .86;  0+.9*7-.4 = 5.9;  2+.9*.2-.3 = 1.88;  1+0-.2 = .8 (terminal: no bootstrap)
    # A3 = .8; A2 = 1.88 + .72*.8 = 2.456; A1 = 5.9 (trace cut at the time limit); A0 = .86 + .72*5.9 = 5.108
    assert adv[:, 0].tolist() == pytest.approx([5.108, 5.9, 2.456, 0.8], abs=1e-6)
    assert ret[:, 0].tolist() == pytest.approx([5.608, 6.3, 2.756, 1.0], abs=1e-6)
    # the HP memory's TD errors are the same deltas
    delta = td_errors(rewards, values, next_values, terminated, 0.9)
    assert delta[:, 0].tolist() == pytest.approx([0.86, 5.9, 1.88, 0.8], abs=1e-6)


def test_gae_lambda_one_is_the_discounted_return():
    rewards = t([1.0, 2.0, 3.0])
    zeros = torch.zeros(3, 1, dtype=torch.bool)
    adv, ret = gae(rewards, torch.zeros(3, 1), torch.zeros(3, 1), zeros, zeros, 0.5, 1.0)
    assert ret[:, 0].tolist() == pytest.approx([1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0])


class PaysOne(gym.Env):
    """Reward 1 on every step, never terminates; the observation is the step count / 10."""

    observation_space = gym.spaces.Box(0.0, 10.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.k = 0
        return np.array([0.0], np.float32), {}

    def step(self, action):
        self.k += 1
        return np.array([self.k / 10], np.float32), 1.0, False, False, {}


def fixed_point_value(truncation_is_terminal: bool, gamma=0.9, limit=5, iters=400) -> float:
    """Iterate V <- mean GAE return on rollouts of PaysOne under a TimeLimit (V constant over states)."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.wrappers.TimeLimit(PaysOne(), limit)] * 2,
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    envs.reset(seed=0)
    rew, term, trunc = [], [], []
    for _ in range(3 * limit):
        next_obs, r, te, tr, info = envs.step(np.zeros(2, dtype=np.int64))
        final = real_next_obs(next_obs, info, te | tr)
        assert np.all(final[tr] == limit / 10)                 # the real final obs, not the reset one
        rew.append(r), term.append(te), trunc.append(tr)
    rew, term, trunc = (torch.as_tensor(np.array(x)) for x in (rew, term, trunc))
    if truncation_is_terminal:
        term = term | trunc
    v = 0.0
    for _ in range(iters):
        values = torch.full(rew.shape, v)
        _, returns = gae(rew.float(), values, values.clone(), term, trunc, gamma, 0.95)
        v = float(returns.mean())
    return v


def test_time_limit_bootstrap_reaches_the_infinite_horizon_value():
    assert fixed_point_value(truncation_is_terminal=False) == pytest.approx(1 / (1 - 0.9), abs=1e-3)


def test_truncation_as_termination_misses_it():
    # the truncated sums of a 5-step episode average about 4.1, far below 10
    assert fixed_point_value(truncation_is_terminal=True) < 6.0


def test_ppo_bootstraps_from_the_real_final_observation(monkeypatch, tmp_path):
    """In a real PPO rollout, next_values at a time limit are V(final obs), not V(the reset obs)."""
    task = Task(name="PaysOne", gym_id="PaysOne", build=lambda train: gym.wrappers.TimeLimit(PaysOne(), 5),
                domain="test", action="discrete", network="mlp", budget=64, eval_every=64,
                eval_episodes=1, algos=DISCRETE_ALGOS)
    seen = []
    real_gae = ppo.gae

    def spy(rewards, values, next_values, terminated, truncated, gamma, gae_lambda):
        seen.append((values.clone(), next_values.clone(), terminated.clone(), truncated.clone()))
        return real_gae(rewards, values, next_values, terminated, truncated, gamma, gae_lambda)

    monkeypatch.setattr(ppo, "gae", spy)
    args = resolve(ppo.Args(algo="ppo", env="PaysOne", total_steps=64, num_envs=2, steps_per_update=32,
                            out=str(tmp_path), quiet=True, early_stop=False), task)
    ppo.train(args, task)
    values, next_values, terminated, truncated = seen[0]
    assert truncated.any() and not terminated.any()
    # the stored V(s_{t+1}) of the next row is the reset observation's value; the bootstrap must differ
    rows, cols = torch.nonzero(truncated[:-1], as_tuple=True)
    assert torch.all(next_values[rows, cols] != values[rows + 1, cols])
    # and where no episode ended, next_values is simply V of the next stored observation
    keep = ~(terminated | truncated)[:-1]
    assert torch.equal(next_values[:-1][keep], values[1:][keep])


def test_a2c_bootstraps_from_the_real_final_observation(monkeypatch, tmp_path):
    """A2C's rollout too passes V(final obs) at a time limit."""
    task = Task(name="PaysOne", gym_id="PaysOne", build=lambda train: gym.wrappers.TimeLimit(PaysOne(), 3),
                domain="test", action="discrete", network="mlp", budget=40, eval_every=40,
                eval_episodes=1, algos=DISCRETE_ALGOS)
    seen = []
    real_gae = a2c.gae

    def spy(rewards, values, next_values, terminated, truncated, gamma, gae_lambda):
        seen.append((values.clone(), next_values.clone(), terminated.clone(), truncated.clone()))
        return real_gae(rewards, values, next_values, terminated, truncated, gamma, gae_lambda)

    monkeypatch.setattr(a2c, "gae", spy)
    args = resolve(a2c.Args(algo="a2c", env="PaysOne", total_steps=40, num_envs=2, num_steps=5,
                            out=str(tmp_path), quiet=True, early_stop=False), task)
    a2c.train(args, task)
    values, next_values, terminated, truncated = seen[0]
    assert truncated[2].all() and not terminated.any()             # the 3-step limit ends row 2
    assert torch.all(next_values[2] != values[3])                    # V(final obs), not V(reset obs)
    keep = ~(terminated | truncated)[:-1]
    assert torch.equal(next_values[:-1][keep], values[1:][keep])
