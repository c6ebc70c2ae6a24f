"""A run's final networks (``model.pt``) and ``run.py --watch RUN_DIR``: play them again.

At the end of a finished run the Keeper writes ``model.pt`` into the run folder (atomically, before
summary.json): the run's networks as pickled ``torch.nn.Module`` objects (the policy and the value or
Q networks, the target networks; no optimiser, replay buffer or HP memory), with the step, the
algorithm and the task.  A checkpoint (``checkpoint.pt``, written periodically and on SIGTERM) carries
the same networks under ``nets``, so an unfinished run can be watched at its last checkpoint.

    python run.py --watch RUN_DIR [--episodes N] [--capture-video]

loads them and plays the evaluation policy of the run's evaluations (Sec. V-C: argmax of the logits
or of Q, the Gaussian or squashed mean action; no prior, native rewards) on the evaluation envs,
episode k from seed ``seed + 10_000 + k`` (the seeds of the evaluations' episodes, so the first
``eval_episodes`` returns are the final evaluation's), and prints each episode's return.  With
``--capture-video`` each episode is filmed into ``RUN_DIR/videos-watch/`` (gymnasium's RecordVideo).
Bad input (not a run folder, no networks) is one line and exit status 2.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from runkeeper.files import atomic_write

MODEL_FILE = "model.pt"
MODEL_FORMAT = 1
WATCH_VIDEOS = "videos-watch"
#: the part that acts in evaluation, by the name the algorithm gives it in the Keeper's ``parts``
POLICY_PARTS = ("agent", "q_net", "actor")


class WatchError(ValueError):
    """Bad input to ``--watch``: one line naming the argument and what to do."""


def networks(parts: dict) -> dict[str, nn.Module]:
    """The parts that are networks (optimisers, replay buffers and the HP hook are left out)."""
    return {k: v for k, v in parts.items() if isinstance(v, nn.Module)}


def save_model(run_dir: Path, nets: dict[str, nn.Module], step: int, algo: str, task: str) -> Path:
    """``model.pt``: the networks, written all at once (runkeeper/files.py: ``atomic_write``)."""
    state = {"format": MODEL_FORMAT, "step": int(step), "algo": algo, "task": task, "nets": nets}
    return atomic_write(Path(run_dir) / MODEL_FILE, lambda fh: torch.save(state, fh))


def load_model(path: str | Path) -> tuple[dict[str, nn.Module], int, str]:
    """(networks on the CPU, their training step, which file) from a run folder (its model.pt, else
    its checkpoint.pt), or from a model.pt / checkpoint.pt given directly; ``WatchError`` if none."""
    from runkeeper.checkpoint import CHECKPOINT_FILE
    path = Path(path)
    if path.is_dir():
        for name in (MODEL_FILE, CHECKPOINT_FILE):
            if (path / name).is_file():
                path = path / name
                break
        else:
            finished = (path / "summary.json").is_file()
            raise WatchError(f"--watch: {path} has neither {MODEL_FILE} nor {CHECKPOINT_FILE}" +
                             (" (a run finished by an older version of the code keeps no networks)" if finished
                              else "; give a run folder of a finished run, or of an unfinished one with a checkpoint"))
    elif not path.is_file():
        raise WatchError(f"--watch: {path} does not exist; give a run folder (<out>/<task>/<algo>/seed<k>)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 -- a truncated or foreign file
        raise WatchError(f"--watch: {path} cannot be read ({type(exc).__name__}); it is not a model.pt or "
                         "checkpoint.pt of this code") from None
    nets = state.get("nets") if isinstance(state, dict) else None
    if not isinstance(nets, dict) or not any(k in nets for k in POLICY_PARTS):
        raise WatchError(f"--watch: {path} holds no networks (a checkpoint from an older version of the code); "
                         "let the run finish, or rerun it")
    for net in nets.values():
        net.eval()
    return nets, int(state.get("step", 0)), path.name


def read_config(run_dir: Path) -> dict:
    path = Path(run_dir) / "config.json"
    try:
        config = json.loads(path.read_text())
        if not isinstance(config.get("args"), dict):
            raise ValueError("no args")
    except (OSError, ValueError, AttributeError):
        raise WatchError(f"--watch: {path} is missing or unreadable; give a run folder written by run.py "
                         "(<out>/<task>/<algo>/seed<k>)") from None
    return config


def greedy_policy(nets: dict[str, nn.Module], action_space) -> Callable[[np.ndarray], np.ndarray]:
    """The evaluation policy the run's evaluations use (no prior): ``ActorCritic.greedy`` for A2C,
    PPO and RND-PPO, argmax Q for DQN, the actor's mean action for SAC."""
    if "agent" in nets:
        return nets["agent"].greedy(action_space, torch.device("cpu"))
    if "q_net" in nets:
        q_net = nets["q_net"]

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return q_net(torch.as_tensor(obs)).argmax(dim=1).cpu().numpy()
        return act
    actor = nets["actor"]

    def mean(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs), dtype=torch.float32).reshape(len(obs), -1)
            return actor.mean_action(x).cpu().numpy()
    return mean


def watch(run_dir: str | Path, episodes: int = 1, capture_video: bool = False, task=None) -> list[float]:
    """Play ``episodes`` episodes of the run's evaluation policy; returns their returns (native
    rewards).  ``task`` is the run's task (run.py resolves it from config.json)."""
    import gymnasium as gym

    from runkeeper.runlog import EVAL_SEED_OFFSET
    folder = Path(run_dir)
    config = read_config(folder if folder.is_dir() else folder.parent)
    nets, _, _ = load_model(folder)
    seed = int(config["args"].get("seed", 0))
    env = task.make_env(train=False, with_predicates=False)
    if capture_video:
        from runkeeper.track import enable_rgb_render
        enable_rgb_render(env)
        out = (folder if folder.is_dir() else folder.parent) / WATCH_VIDEOS
        env = gym.wrappers.RecordVideo(env, str(out), episode_trigger=lambda ep: True, name_prefix="watch",
                                       disable_logger=True)
    policy = greedy_policy(nets, env.action_space)
    returns = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + EVAL_SEED_OFFSET + k)
            total, done = 0.0, False
            while not done:
                action = policy(np.asarray(obs)[None])[0]
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = bool(terminated or truncated)
            returns.append(total)
    finally:
        env.close()
    return returns
