"""A run's final networks (``model.pt``) and ``run.py --watch RUN_DIR``: play them again.

At the end of a finished run the Keeper writes ``model.pt`` into the run folder (atomically, before
summary.json): the run's networks as pickled ``torch.nn.Module`` objects (the policy and the value or
Q networks, the target networks; no optimiser, replay buffer or HP memory), with the step, the
algorithm and the task.  A checkpoint (``checkpoint.pt``, written periodically and on SIGTERM) carries
the same networks under ``nets``, so an unfinished run can be watched at its last checkpoint.

    python run.py --watch RUN_DIR [--episodes N] [--capture-video] [--explain]

loads them and plays the evaluation policy of the run's evaluations (Sec. V-C: argmax of the logits
or of Q, the Gaussian or squashed mean action; no prior, native rewards) on the evaluation envs,
episode k from seed ``seed + 10_000 + k`` (the seeds of the evaluations' episodes, so the first
``eval_episodes`` returns are the final evaluation's), and prints each episode's return.  With
``--capture-video`` each episode is filmed into ``RUN_DIR/videos-watch/`` (gymnasium's RecordVideo).
With ``--explain`` (discrete-action H-variants) the first episode is also traced for the explain page,
``RUN_DIR/watch-explain/explain.html``: the prior's terms at the run's final beta_t (0 where the
schedule anneals to its end, so the page then shows the sub-scores' terms as zero) with the HP memory
of the run's checkpoint.pt, frozen; the argmax the evaluation takes does not use them.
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
#: the branch label of a watched decision (the explain page shows it as written)
EVAL_BRANCH = "evaluation: argmax pi, the prior's terms shown but not applied"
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


def _read(path: Path):
    """A model.pt (torch's file), or a checkpoint.pt through its checksum (runkeeper/checkpoint.py)."""
    from runkeeper.checkpoint import CHECKPOINT_FILE, load_checkpoint
    if path.name == CHECKPOINT_FILE:
        return load_checkpoint(path.parent)
    return torch.load(path, map_location="cpu", weights_only=False)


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
        state = _read(path)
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


def explain_episode(run_dir: str | Path, task, out: Path | None = None) -> tuple[Path, int, float]:
    """``--watch RUN_DIR --explain``: play one episode of the evaluation policy and trace it for the
    explain page (runkeeper/explain_view.py), with the prior's terms at the run's final beta_t
    (the schedule's value at the networks' step) and its HP memory frozen as checkpoint.pt left it;
    returns (page, decisions traced, beta).  Discrete-action H-variants (h-a2c, h-ppo, h-dqn) only:
    the trace explains the evaluation's argmax by the prior's terms, which the greedy action itself
    ignores (Sec. V-C)."""
    import base64
    import types

    from hp_hr.hooks import PriorHook
    from hp_hr.potential import final_info_field, next_potential, shaped_reward, vector_phi
    from hp_hr.schedules import beta_schedule
    from hp_hr.subscores import soft_advantage
    from runkeeper.audit import AuditLog
    from runkeeper.checkpoint import CHECKPOINT_FILE
    from runkeeper.envs import action_names, make_vector_env, obs_tensor
    from runkeeper.explain_view import write_html
    from runkeeper.runlog import EVAL_SEED_OFFSET
    from runkeeper.track import enable_rgb_render, png_bytes
    folder = Path(run_dir)
    folder = folder if folder.is_dir() else folder.parent
    a = read_config(folder)["args"]
    nets, step, _ = load_model(run_dir)
    if not float(a.get("beta0", 0.0)) > 0 or not ("agent" in nets or "q_net" in nets):
        raise WatchError(f"--explain: {folder} is a run of {a.get('algo')} without the prior on discrete actions; "
                         "the watch trace explains h-a2c, h-ppo and h-dqn runs (beta0 > 0)")
    try:
        ckpt = _read(folder / CHECKPOINT_FILE)
        hook_state = ckpt["parts"]["hook"]
    except Exception:  # noqa: BLE001 -- missing, unreadable or without the hook
        raise WatchError(f"--explain: {folder / CHECKPOINT_FILE} with the prior's memory is missing or unreadable "
                         "(a run with --checkpoint-every 0 keeps none); --watch without --explain still plays it") from None
    ns = types.SimpleNamespace(**{**a, "weights_v": tuple(a["weights_v"])})
    envs = make_vector_env(task, 1, int(a["seed"]), train=False, alpha=a.get("alpha_v"))
    hook = PriorHook(ns, envs.single_observation_space, envs.single_action_space)
    hook.load_state_dict(hook_state)
    beta = float(beta_schedule(float(a["beta0"]), step, int(a["total_steps"]), float(a["beta_anneal"])))
    out = Path(out) if out is not None else folder / "watch-explain"
    out.mkdir(parents=True, exist_ok=True)
    first = envs.envs[0]
    log = AuditLog(out, 1, hook.prior, action_names(first), task.predicate_names, getattr(first, "alpha", ()),
                   float(a["gamma"]), float(a["lam"]), max_records=1, trace=True,
                   meta={"task": task.name, "algo": a.get("algo"), "seed": a.get("seed"), "total_steps": step,
                         "watch_beta": beta})
    base = first.unwrapped

    def frame():
        image = base.render() if enable_rgb_render(base) else None
        return base64.b64encode(png_bytes(image)).decode("ascii") if isinstance(image, np.ndarray) else None

    obs, info = envs.reset(seed=int(a["seed"]) + EVAL_SEED_OFFSET)
    phi_s, t, done = vector_phi(info, 1), 0, False
    try:
        while not done and log.trace_live:
            state = int(hook.memory.codes(np.asarray(obs)[:1])[0])
            psi_s = info.get("psi")
            with torch.no_grad():
                if "agent" in nets:
                    head, _ = nets["agent"](obs_tensor(obs, torch.device("cpu")))
                    adv = soft_advantage(head).numpy() if a.get("danda") == "soft" else None
                    _, h_hat = hook.scores(obs, adv, info, phi_s, update=False)
                    action = head.argmax(-1).numpy()
                    log.decision(t, state, int(action[0]), head[0], torch.as_tensor(np.asarray(h_hat[0])), beta,
                                 branch=EVAL_BRANCH, frame=frame)
                else:
                    q = nets["q_net"](torch.as_tensor(obs)).numpy()
                    _, h_hat = hook.scores(obs, q, info, phi_s, update=False, numpy=True, centre=True)
                    action = q.argmax(-1)
                    log.greedy_decision(t, state, int(action[0]), q[0], h_hat[0], beta, frame=frame)
            obs, reward, terminated, truncated, info = envs.step(action)
            done = bool(terminated[0] or truncated[0])
            phi_next = next_potential(info, terminated, truncated)
            shaped = shaped_reward(reward, phi_s, phi_next, float(a["gamma"]), float(a["lam"]))
            psi_next = final_info_field(info, "psi", np.array([done]))[0] if psi_s is not None and "psi" in info else None
            log.reward(t, float(reward[0]), float(shaped[0]), None if psi_next is None else np.asarray(psi_s[0]),
                       psi_next, bool(terminated[0]), task.predicate_names)
            phi_s, t = vector_phi(info, 1), t + 1
    finally:
        log.close()
        envs.close()
    page, _, n = write_html(out, out / "explain.html", None)
    return Path(page), n, beta
