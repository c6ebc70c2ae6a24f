"""Box2D tasks: LunarLander-v2, LunarLanderContinuous-v2, BipedalWalker-v3 (Sec. V-A).

Today's gymnasium no longer ships the paper's ``LunarLander-v2``: ``LunarLander-v3`` is the same
task with bug fixes, and its continuous version is ``gym.make("LunarLander-v3", continuous=True)``.
We use those and keep the paper's names.  Budgets (Sec. IV-E): 3 M steps, evaluation every 50 k
steps; the paper gives no episode count for Box2D evaluations, we use 10.

Predicates (Sec. III-B: distance/orientation to the landing pad, velocity penalties, leg contact,
uprightness), all from the observation vector unless said otherwise.

LunarLander observation: (x, y, vx, vy, angle, angular velocity, left leg contact, right leg
contact), with the pad centred at (0, 0) in these normalised units.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from hp_hr.potential import PredicateSet
from predicates.task import CONTINUOUS_ALGOS, DISCRETE_ALGOS, Task

#: normalisers of the LunarLander predicates, in observation units
LANDER_MAX_DIST = math.hypot(1.0, 1.5)     # |x| < 1 on screen, the lander starts near y = 1.4
LANDER_MAX_TILT = math.pi / 2              # lying on its side
LANDER_MAX_SPEED = 2.0                     # beyond this the lander is falling freely
#: "hard descent near the ground": below this height, faster than this downwards
LANDER_LOW = 0.25
LANDER_HARD_DESCENT = -0.6


class LunarLanderPredicates(PredicateSet):
    """pad_proximity = 1 - min(1, |(x, y)| / hypot(1, 1.5))   (obs[0], obs[1]);
    upright        = 1 - min(1, |angle| / (pi / 2))            (obs[4]);
    slow           = 1 - min(1, |(vx, vy)| / 2)                (obs[2], obs[3]) -- the velocity
                     penalty written as a value in [0, 1];
    legs_down      = (left contact + right contact) / 2        (obs[6], obs[7]).
    Safety: a crash -- the body touched the ground (``env.unwrapped.game_over``) or the lander left
    the screen (|x| >= 1), the env's own -100 endings -- or a hard descent near the ground
    (y < 0.25 while vy < -0.6)."""

    names = ("pad_proximity", "upright", "slow", "legs_down")

    def psi(self, env, obs, info):
        x, y, vx, vy, angle, _, left, right = obs.tolist()
        return np.array([max(0.0, 1.0 - math.hypot(x, y) / LANDER_MAX_DIST),
                         max(0.0, 1.0 - abs(angle) / LANDER_MAX_TILT),
                         max(0.0, 1.0 - math.hypot(vx, vy) / LANDER_MAX_SPEED),
                         (left + right) / 2.0])

    def violation(self, env, obs, info, action):
        x, y, vy = float(obs[0]), float(obs[1]), float(obs[3])
        crashed = bool(env.unwrapped.game_over) or abs(x) >= 1.0
        return crashed or (y < LANDER_LOW and vy < LANDER_HARD_DESCENT)


#: BipedalWalker's course (gymnasium.envs.box2d.bipedal_walker constants): the hull starts at
#: TERRAIN_STARTPAD * TERRAIN_STEP / 2 and the episode ends successfully past
#: (TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP
WALKER_START_X = 20 * (14 / 30) / 2
WALKER_FINISH_X = (200 - 10) * (14 / 30)
WALKER_MAX_TILT = math.pi / 4


class BipedalWalkerPredicates(PredicateSet):
    """upright     = 1 - min(1, |hull angle| / (pi / 4))                        (obs[0]);
    progress    = (hull x - start x) / (finish x - start x), clipped, with hull x read from
                  ``env.unwrapped.hull.position.x`` (the observation has no position);
    leg_contact = 1 when at least one leg touches the ground                  (obs[8], obs[13]).
    Safety: the hull touched the ground (``env.unwrapped.game_over``) or the walker fell off the
    left edge (hull x < 0): the env's own -100 endings."""

    names = ("upright", "progress", "leg_contact")

    def psi(self, env, obs, info):
        hull_x = float(env.unwrapped.hull.position.x)
        progress = (hull_x - WALKER_START_X) / (WALKER_FINISH_X - WALKER_START_X)
        return np.array([max(0.0, 1.0 - abs(float(obs[0])) / WALKER_MAX_TILT),
                         min(1.0, max(0.0, progress)),
                         1.0 if (obs[8] > 0.5 or obs[13] > 0.5) else 0.0])

    def violation(self, env, obs, info, action):
        u = env.unwrapped
        return bool(u.game_over) or float(u.hull.position.x) < 0.0


TASKS = [
    Task(name="LunarLander-v2", gym_id="LunarLander-v3", build=lambda train: gym.make("LunarLander-v3"),
         domain="box2d", action="discrete", network="mlp", budget=3_000_000, eval_every=50_000,
         eval_episodes=10, algos=DISCRETE_ALGOS, predicates=LunarLanderPredicates,
         max_episode_steps=1000,
         note="the paper's LunarLander-v2 is gymnasium's LunarLander-v3 today",
         paper_pairs=(("ppo", "h-ppo"),)),
    Task(name="LunarLanderContinuous-v2", gym_id="LunarLander-v3",
         build=lambda train: gym.make("LunarLander-v3", continuous=True),
         domain="box2d", action="continuous", network="mlp", budget=3_000_000, eval_every=50_000,
         eval_episodes=10, algos=CONTINUOUS_ALGOS, predicates=LunarLanderPredicates,
         max_episode_steps=1000,
         note="LunarLander-v3 with continuous=True stands for the paper's LunarLanderContinuous-v2;"
              " Table 3c's SAC pair on 'Lunar Lander-v2' runs here",
         paper_pairs=(("sac", "h-sac"),)),
    Task(name="BipedalWalker-v3", gym_id="BipedalWalker-v3", build=lambda train: gym.make("BipedalWalker-v3"),
         domain="box2d", action="continuous", network="mlp", budget=3_000_000, eval_every=50_000,
         eval_episodes=10, algos=CONTINUOUS_ALGOS, predicates=BipedalWalkerPredicates,
         max_episode_steps=1600, paper_pairs=(("sac", "h-sac"),)),
]
