"""The numbers the paper reports (Sec. VII, Tables 2, 3 and 3a-3d), for the report's table that
puts a measured pair beside the paper's figure for the same pair (``table_vs_paper``).

Each entry is (ΔSteps80 %, ΔFinal %, ΔStab %) and the Holm-adjusted p of each, as printed (the
paper gives the p-values to one decimal, so 0.0 means < 0.05).  Sign convention as in the report: a
positive Δ means the H-variant is better.  A task of this project that is not one of the paper's
(a smaller version of one, or a task the paper does not run) is compared with its paper task where
one exists (``COUNTERPART``) and otherwise with the paper's domain median (Table 3) or aggregate
(Table 2).
"""
from __future__ import annotations

def _row(steps: tuple[float, float], final: tuple[float, float], stab: tuple[float, float]):
    """One pair's entry from its (delta %, adjusted p) per endpoint: ((deltas), (p-values))."""
    return (steps[0], final[0], stab[0]), (steps[1], final[1], stab[1])


#: Tables 3a-3d: (paper task, pair) -> ((d_steps, d_final, d_stab), (adj p steps, final, stab)),
#: written endpoint by endpoint as (delta %, adjusted p)
PAIRS: dict[tuple[str, str], tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    ("Breakout-RAM", "DQN→H-DQN"): _row(steps=(30.1, 0.0), final=(5.5, 1.0), stab=(58.1, 0.5)),
    ("Breakout-RAM", "PPO→H-PPO"): _row(steps=(20.0, 0.1), final=(10.9, 0.2), stab=(14.0, 1.0)),
    ("Montezuma-RAM", "DQN→H-DQN"): _row(steps=(35.7, 0.0), final=(3.8, 1.0), stab=(37.3, 1.0)),
    ("Montezuma-RAM", "PPO→H-PPO"): _row(steps=(32.1, 0.0), final=(10.1, 0.5), stab=(42.8, 1.0)),
    ("MsPacman-RAM", "DQN→H-DQN"): _row(steps=(26.6, 0.0), final=(0.5, 1.0), stab=(-31.0, 1.0)),
    ("MsPacman-RAM", "PPO→H-PPO"): _row(steps=(24.7, 0.0), final=(3.2, 1.0), stab=(30.8, 1.0)),
    ("Pong-RAM", "DQN→H-DQN"): _row(steps=(30.4, 0.0), final=(13.9, 0.2), stab=(55.4, 1.0)),
    ("Pong-RAM", "PPO→H-PPO"): _row(steps=(34.4, 0.0), final=(5.2, 1.0), stab=(21.2, 1.0)),
    ("SpaceInvaders-RAM", "DQN→H-DQN"): _row(steps=(19.0, 0.0), final=(7.9, 1.0), stab=(45.5, 1.0)),
    ("SpaceInvaders-RAM", "PPO→H-PPO"): _row(steps=(28.8, 0.0), final=(-3.2, 1.0), stab=(35.7, 1.0)),
    ("MiniGrid-DoorKey-8x8", "A2C→H-A2C"): _row(steps=(26.5, 0.0), final=(5.7, 0.0), stab=(61.1, 1.0)),
    ("MiniGrid-DoorKey-8x8", "PPO→H-PPO"): _row(steps=(27.5, 0.0), final=(5.8, 0.1), stab=(63.5, 1.0)),
    ("Sokoban-10x10", "A2C→H-A2C"): _row(steps=(35.7, 0.0), final=(2.1, 1.0), stab=(66.5, 0.4)),
    ("Sokoban-10x10", "PPO→H-PPO"): _row(steps=(30.9, 0.0), final=(8.1, 0.0), stab=(40.0, 1.0)),
    ("BipedalWalker-v3", "SAC→H-SAC"): _row(steps=(19.8, 0.1), final=(5.9, 1.0), stab=(22.5, 1.0)),
    ("LunarLander-v2", "PPO→H-PPO"): _row(steps=(35.5, 0.0), final=(-0.5, 0.9), stab=(70.5, 1.0)),
    ("LunarLander-v2", "SAC→H-SAC"): _row(steps=(33.6, 0.0), final=(8.9, 0.3), stab=(40.3, 1.0)),
    ("CoinRun", "PPO→H-PPO"): _row(steps=(26.2, 0.0), final=(3.5, 1.0), stab=(48.2, 1.0)),
}

#: Table 3, domain medians (ΔSteps, ΔFinal, ΔStab)
DOMAINS: dict[str, tuple[float, float, float]] = {
    "atari": (29.4, 7.3, 40.3),
    "grid": (29.2, 6.9, 28.7),
    "box2d": (33.6, 2.0, 43.5),          # the paper's "Continuous" (LunarLander-v2, BipedalWalker-v3)
}

#: Table 2 and Sec. VII: the medians over all pairs with their 95% CIs
AGGREGATE = {"d_steps_pct": (29.4, 26.3, 32.3), "d_final_pct": (6.7, 1.9, 8.3), "d_stab_pct": (42.6, 19.3, 51.3)}

#: this project's smaller tasks and the paper task each stands for
COUNTERPART = {"MiniGrid-DoorKey-5x5": "MiniGrid-DoorKey-8x8", "Sokoban-7x7": "Sokoban-10x10",
               "LunarLanderContinuous-v2": "LunarLander-v2"}


def paper_figure(task: str, pair: str, domain: str) -> tuple[str, tuple[float, float, float],
                                                             tuple[float, float, float] | None]:
    """(what the figure is, (d_steps, d_final, d_stab), adjusted p's or None) for a measured pair."""
    for name in (task, COUNTERPART.get(task, "")):
        if (name, pair) in PAIRS:
            deltas, p = PAIRS[(name, pair)]
            return (f"{name} {pair}" if name == task else f"{name} {pair} (the paper's larger task)"), deltas, p
    if domain in DOMAINS:
        return f"Table 3 median, {domain} domain", DOMAINS[domain], None
    return "Table 2 median over all pairs", tuple(v[0] for v in AGGREGATE.values()), None
