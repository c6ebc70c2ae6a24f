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

#: Tables 3a-3d: (paper task, pair) -> ((d_steps, d_final, d_stab), (adj p steps, final, stab))
PAIRS: dict[tuple[str, str], tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    ("Breakout-RAM", "DQN→H-DQN"): ((30.1, 5.5, 58.1), (0.0, 1.0, 0.5)),
    ("Breakout-RAM", "PPO→H-PPO"): ((20.0, 10.9, 14.0), (0.1, 0.2, 1.0)),
    ("Montezuma-RAM", "DQN→H-DQN"): ((35.7, 3.8, 37.3), (0.0, 1.0, 1.0)),
    ("Montezuma-RAM", "PPO→H-PPO"): ((32.1, 10.1, 42.8), (0.0, 0.5, 1.0)),
    ("MsPacman-RAM", "DQN→H-DQN"): ((26.6, 0.5, -31.0), (0.0, 1.0, 1.0)),
    ("MsPacman-RAM", "PPO→H-PPO"): ((24.7, 3.2, 30.8), (0.0, 1.0, 1.0)),
    ("Pong-RAM", "DQN→H-DQN"): ((30.4, 13.9, 55.4), (0.0, 0.2, 1.0)),
    ("Pong-RAM", "PPO→H-PPO"): ((34.4, 5.2, 21.2), (0.0, 1.0, 1.0)),
    ("SpaceInvaders-RAM", "DQN→H-DQN"): ((19.0, 7.9, 45.5), (0.0, 1.0, 1.0)),
    ("SpaceInvaders-RAM", "PPO→H-PPO"): ((28.8, -3.2, 35.7), (0.0, 1.0, 1.0)),
    ("MiniGrid-DoorKey-8x8", "A2C→H-A2C"): ((26.5, 5.7, 61.1), (0.0, 0.0, 1.0)),
    ("MiniGrid-DoorKey-8x8", "PPO→H-PPO"): ((27.5, 5.8, 63.5), (0.0, 0.1, 1.0)),
    ("Sokoban-10x10", "A2C→H-A2C"): ((35.7, 2.1, 66.5), (0.0, 1.0, 0.4)),
    ("Sokoban-10x10", "PPO→H-PPO"): ((30.9, 8.1, 40.0), (0.0, 0.0, 1.0)),
    ("BipedalWalker-v3", "SAC→H-SAC"): ((19.8, 5.9, 22.5), (0.1, 1.0, 1.0)),
    ("LunarLander-v2", "PPO→H-PPO"): ((35.5, -0.5, 70.5), (0.0, 0.9, 1.0)),
    ("LunarLander-v2", "SAC→H-SAC"): ((33.6, 8.9, 40.3), (0.0, 0.3, 1.0)),
    ("CoinRun", "PPO→H-PPO"): ((26.2, 3.5, 48.2), (0.0, 1.0, 1.0)),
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
