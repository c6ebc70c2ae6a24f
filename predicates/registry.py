"""The task registry: paper task name -> env constructor, wrappers, predicates and protocol metadata.

Each task family's module (``predicates/atari.py``, ``sokoban.py``, ``minigrid.py``, ``procgen.py``,
``box2d.py``, ``classic.py``) defines a module-level list ``TASKS``; this module collects them.
Any other gymnasium id is accepted too: it runs with Phi = 0 and no safety predicates (docs/design.md §4).
"""
from __future__ import annotations

import difflib
import importlib

import gymnasium as gym

from predicates.task import CONTINUOUS_ALGOS, DISCRETE_ALGOS, Task

# modules that hold the tasks' definitions, in the order --help lists them
_FAMILIES = ("predicates.atari", "predicates.sokoban", "predicates.minigrid", "predicates.procgen",
             "predicates.box2d", "predicates.classic")


class TaskError(ValueError):
    """An unknown task name; the message lists the valid names and the closest match."""


def _load() -> dict[str, Task]:
    tasks: dict[str, Task] = {}
    for modname in _FAMILIES:
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name == modname:      # that family has not been written yet
                continue
            raise
        for task in mod.TASKS:
            tasks[task.name] = task
    return tasks


_TASKS: dict[str, Task] | None = None


def all_tasks() -> dict[str, Task]:
    global _TASKS
    if _TASKS is None:
        _TASKS = _load()
    return _TASKS


def task_names() -> list[str]:
    return list(all_tasks())


def paper_task_names() -> list[str]:
    return [n for n, t in all_tasks().items() if t.paper_pairs]


#: packages that register their gymnasium ids only once imported (gymnasium 1.x loads no plugins), by prefix
_REGISTERED_BY = {"MiniGrid-": "minigrid", "BabyAI-": "minigrid", "ALE/": "ale_py"}
_MINIGRID = ("MiniGrid-", "BabyAI-")


def _register(name: str) -> None:
    """Import the package that registers ``name`` (MiniGrid, ALE) if it is installed."""
    for prefix, package in _REGISTERED_BY.items():
        if name.startswith(prefix) and name not in gym.registry:
            try:
                module = importlib.import_module(package)
            except ImportError:
                return
            if package == "ale_py":
                gym.register_envs(module)


def generic_task(env_id: str) -> Task:
    """Any registered gymnasium id: Phi = 0, no predicates, budgets from the classic defaults.  A MiniGrid
    id gets the full-grid RGB view of the DoorKey tasks (its own observation is a Dict the networks
    cannot take); an id whose observations are not an array is refused by run.py's preflight."""
    spec = gym.spec(env_id)
    if env_id.startswith(_MINIGRID):
        from predicates.minigrid import make_doorkey
        build, note = (lambda train: make_doorkey(env_id)), "generic MiniGrid id: full-grid RGB (tile 8), Phi = 0"
    else:
        build, note = (lambda train: gym.make(env_id)), "generic gymnasium id: Phi = 0"
    env = build(True)
    try:
        discrete = isinstance(env.action_space, gym.spaces.Discrete)
        image = isinstance(env.observation_space, gym.spaces.Box) and len(env.observation_space.shape) == 3
    finally:
        env.close()
    return Task(name=env_id, gym_id=env_id, build=build, domain="generic",
                action="discrete" if discrete else "continuous", network="cnn" if image else "mlp",
                budget=100_000, eval_every=5_000, eval_episodes=10,
                algos=DISCRETE_ALGOS if discrete else CONTINUOUS_ALGOS,
                max_episode_steps=spec.max_episode_steps, note=note)


def get_task(name: str) -> Task:
    """The task called ``name`` (a paper name, a small test task, or any gymnasium id)."""
    tasks = all_tasks()
    if name in tasks:
        return tasks[name]
    _register(name)
    if name in gym.registry:
        return generic_task(name)
    close = difflib.get_close_matches(name, list(tasks) + list(gym.registry), n=1, cutoff=0.5)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise TaskError(f"--env: unknown task {name!r}.{hint} Valid tasks: {', '.join(tasks)}"
                    " (or any registered gymnasium id).")
