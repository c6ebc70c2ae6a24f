"""A worked example of your own heuristics (Sec. VIII-B): a predicate set for CartPole-v1 that
rewards a slow pole, loaded with

    python run.py --algo h-ppo --env CartPole-v1 --predicates examples/my_predicates.py:CalmPole
"""
import numpy as np

from hp_hr.potential import PredicateSet


class CalmPole(PredicateSet):
    """psi_calm: 1 - |theta_dot| / 3 (angular speed of the pole, observation index 3), in [0, 1].
    psi_upright: 1 - |theta| / 0.2095 (index 2; 0.2095 rad is where CartPole-v1 terminates).
    Safety: the pole leans beyond half of the termination angle."""

    names = ("calm", "upright")

    def psi(self, env, obs, info):
        return np.clip([1.0 - abs(float(obs[3])) / 3.0, 1.0 - abs(float(obs[2])) / 0.2095], 0.0, 1.0)

    def violation(self, env, obs, info, action):
        return abs(float(obs[2])) > 0.105
