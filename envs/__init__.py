"""Environments written for this project and registered with gymnasium (docs/design.md §1).

Importing ``envs`` registers:

* ``Sokoban-10x10-v0`` -- the paper's Sokoban-10x10 (Sec. V-A): 10x10, 3 boxes, 120 steps.
* ``Sokoban-7x7-v0``   -- a small variant for tests and demos: 7x7, 2 boxes, 60 steps.
* ``ProcgenCoinRun-v0`` -- our gymnasium adapter over procgen's CoinRun (``envs/coinrun.py``);
  procgen itself is imported only when the env is made.
"""
from __future__ import annotations

import gymnasium as gym

SOKOBAN_IDS = {"Sokoban-10x10-v0": dict(size=10, num_boxes=3, max_episode_steps=120),
               "Sokoban-7x7-v0": dict(size=7, num_boxes=2, max_episode_steps=60)}

for _id, _cfg in SOKOBAN_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="envs.sokoban:SokobanEnv",
                     max_episode_steps=_cfg["max_episode_steps"],
                     kwargs={"size": _cfg["size"], "num_boxes": _cfg["num_boxes"]})

if "ProcgenCoinRun-v0" not in gym.registry:
    gym.register(id="ProcgenCoinRun-v0", entry_point="envs.coinrun:CoinRunEnv")
