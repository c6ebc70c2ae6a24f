"""What an algorithm knows about its task: an env factory plus the task's metadata (docs/design.md §1).

The registry that fills these in for the paper's ten tasks lives with the predicates
(``predicates/registry.py``); algorithms receive a ``Task`` and never look a task up by name.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import gymnasium as gym

from hp_hr.potential import NoPredicates, PredicateSet, PredicateWrapper
from hp_hr.variants import acting_in

DISCRETE_ALGOS = acting_in("discrete")          # from the one registry of names, hp_hr/variants.py
CONTINUOUS_ALGOS = acting_in("continuous")


def clip_reward(r) -> float:
    """Atari's training reward: the native reward clipped to [-1, 1] (Sec. V-A, docs/design.md §2)."""
    return float(min(1.0, max(-1.0, float(r))))


@dataclass(frozen=True)
class Task:
    """One task of the protocol.  Budgets and schedules are in *agent steps* (env.step calls)."""

    name: str                                   # paper name ("Pong-RAM") or a gymnasium id
    gym_id: str                                 # the gymnasium id actually made ("ALE/Pong-v5")
    build: Callable[[bool], gym.Env]            # build(train) -> env with the task's wrappers
                                                # (make_env adds the statistics and the reward clip)
    domain: str                                 # atari | grid | procgen | box2d | classic
    action: str                                 # discrete | continuous
    network: str                                # mlp | cnn (Sec. IV-D backbones)
    budget: int                                 # paper budget (Sec. V-A), agent steps
    eval_every: int                             # evaluation interval (Sec. V-C), agent steps
    eval_episodes: int                          # deterministic episodes per evaluation
    algos: tuple[str, ...]                      # algorithms that can act here
    predicates: Callable[[], PredicateSet] = NoPredicates
    default_alpha: tuple[float, ...] | None = None  # None: uniform 1/J (Table 1)
    reward_clip: bool = False                   # Atari: train on clip(r, -1, 1) (Sec. IV-D, V-A)
    max_episode_steps: int | None = None
    note: str = ""                              # e.g. which modern id stands for the paper's
    paper_pairs: tuple[tuple[str, str], ...] = field(default=())  # (base, H-variant) pairs of Table 3

    @property
    def predicate_names(self) -> tuple[str, ...]:
        return tuple(self.predicates().names)

    @property
    def has_lookahead(self) -> bool:
        return bool(self.predicates().has_lookahead)

    def make_env(self, train: bool = True, alpha: Sequence[float] | None = None,
                 with_predicates: bool = True) -> gym.Env:
        """A fresh env: the task's wrappers, gymnasium's episode statistics (``info["episode"]`` at an
        episode's end: the return and length train.csv logs), on a training env the reward clip
        where the task has one (Atari), then the predicate wrapper (Phi, safety, lookahead).  The
        statistics come before the clip, so they count the native score.

        Seed it through its first ``reset(seed=...)`` (the vector env does that).
        """
        env = gym.wrappers.RecordEpisodeStatistics(self.build(train))
        if train and self.reward_clip:
            env = gym.wrappers.TransformReward(env, clip_reward)
        if with_predicates:
            preds = self.predicates()
            env = PredicateWrapper(env, preds, alpha if alpha is not None else self.default_alpha)
        return env
