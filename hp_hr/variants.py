"""The one registry of algorithm names: which file implements each, its base algorithm, which hooks
its name switches on (docs/design.md §1) and which action spaces it can act in.

An H-variant is its base algorithm's file with the hooks on: ``h-X`` has HP (beta0 = 0.6) and HR
(lambda = 0.5), ``pbrs-ppo`` HR only, the base algorithms and ``rnd-ppo`` neither (Sec. IV-B, the
heuristic knobs of Sec. IV-D).  Everything that needs a list of algorithms (run.py, the argument
defaults, the task registry, the protocol and the report) reads it here.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    name: str
    module: str                   # the algorithm file that implements it ("algorithms.ppo")
    base: str                     # the algorithm it is compared with (itself for a base algorithm)
    beta0: float                  # default HP strength (0: the prior is off)
    lam: float                    # default HR strength (0: no shaping)
    actions: tuple[str, ...]      # "discrete" and/or "continuous"


_BOTH = ("discrete", "continuous")
VARIANTS = {v.name: v for v in (
    Variant("dqn", "algorithms.dqn", "dqn", 0.0, 0.0, ("discrete",)),
    Variant("h-dqn", "algorithms.dqn", "dqn", 0.6, 0.5, ("discrete",)),
    Variant("a2c", "algorithms.a2c", "a2c", 0.0, 0.0, _BOTH),
    Variant("h-a2c", "algorithms.a2c", "a2c", 0.6, 0.5, _BOTH),
    Variant("ppo", "algorithms.ppo", "ppo", 0.0, 0.0, _BOTH),
    Variant("h-ppo", "algorithms.ppo", "ppo", 0.6, 0.5, _BOTH),
    Variant("pbrs-ppo", "algorithms.ppo", "ppo", 0.0, 0.5, _BOTH),
    Variant("rnd-ppo", "algorithms.rnd_ppo", "ppo", 0.0, 0.0, _BOTH),
    Variant("sac", "algorithms.sac", "sac", 0.0, 0.0, ("continuous",)),
    Variant("h-sac", "algorithms.sac", "sac", 0.6, 0.5, ("continuous",)),
)}
#: the secondary baselines of Sec. V-B, compared with PPO where PPO runs
SECONDARY = ("pbrs-ppo", "rnd-ppo")


def names() -> tuple[str, ...]:
    return tuple(VARIANTS)


def acting_in(kind: str) -> tuple[str, ...]:
    """The algorithms that can act in a ``kind`` ("discrete" / "continuous") action space."""
    return tuple(n for n, v in VARIANTS.items() if kind in v.actions)


def base_of(name: str) -> str:
    """The base algorithm of a name (``h-ppo`` -> ``ppo``; ``pbrs-ppo``, ``rnd-ppo`` -> ``ppo``); a name
    outside the registry keeps the convention (``h-X`` -> ``X``, anything else -> itself)."""
    if name in VARIANTS:
        return VARIANTS[name].base
    return name[2:] if name.startswith("h-") else name
