"""Small classic-control tasks for tests, demos and the benchmarks (not among the paper's ten).

CartPole-v1 carries two named predicates so that HR has something to shape on a task that runs in
seconds: both are read from the 4-dimensional observation (x, x_dot, theta, theta_dot).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from hp_hr.potential import PredicateSet
from predicates.task import CONTINUOUS_ALGOS, DISCRETE_ALGOS, Task


class CartPolePredicates(PredicateSet):
    """psi_upright: 1 - |theta| / 0.2095 (the pole angle limit of CartPole-v1), clipped to [0, 1].
    psi_centred: 1 - |x| / 2.4 (the cart position limit), clipped to [0, 1].
    Safety: the episode terminated (pole fell or cart left the track)."""

    names = ("upright", "centred")

    def psi(self, env, obs, info):
        x, theta = float(obs[0]), float(obs[2])
        # clipped with Python's min/max: np.clip on two numbers costs more than the env's own step
        return np.array([min(1.0, max(0.0, 1.0 - abs(theta) / 0.2095)), min(1.0, max(0.0, 1.0 - abs(x) / 2.4))])

    def violation(self, env, obs, info, action):
        x, theta = float(obs[0]), float(obs[2])
        return abs(theta) > 0.2095 or abs(x) > 2.4


TASKS = [
    Task(name="CartPole-v1", gym_id="CartPole-v1", build=lambda train: gym.make("CartPole-v1"),
         domain="classic", action="discrete", network="mlp", budget=100_000, eval_every=5_000,
         eval_episodes=10, algos=DISCRETE_ALGOS, predicates=CartPolePredicates,
         note="not a paper task: tests, quick start and benchmarks"),
    Task(name="Pendulum-v1", gym_id="Pendulum-v1", build=lambda train: gym.make("Pendulum-v1"),
         domain="classic", action="continuous", network="mlp", budget=50_000, eval_every=5_000,
         eval_episodes=5, algos=CONTINUOUS_ALGOS,
         note="not a paper task: SAC tests and benchmarks"),
]
