"""Does a run's network still tell states apart?  For actor-critic runs (A2C, PPO and their H-variants)
that kept their final checkpoint: the network on observations of its task, and train.csv around the
point where the run lost what it had learned.

    python results/diagnosis/network.py results/small/MiniGrid-DoorKey-5x5/h-a2c/seed*   # prints
    python results/diagnosis/network.py --csv results/diagnosis/doorkey-a2c/network.csv FOLDERS

The network is fed 1600 observations: 8 envs of the run's task stepped 200 times by uniformly random
actions from seed 12345, the same for every run.  Printed per run:

  conv off / body off   the share of the CNN's output features (the flattened last conv layer) and
                        of the body's 512 output units that are 0 on every one of those observations.
                        A ReLU unit that never fires passes no gradient, so nothing turns it back on.
  value sd, logits sd   the spread over the observations of V(s) and of the policy's logits (mean over
                        the actions); 0 means the network gives the same answer whatever it is shown.
  greedy acts           how often each action is the argmax, i.e. what evaluation does.

From train.csv, in windows of 10k steps: the best window's mean training return; the first later
window whose mean is below half of it ("collapse"); and the mean return, policy entropy, explained
variance of the critic and logged KL(pi' || pi_theta) (H-variants) over the 40k steps that end one window before it (the window just before may
already hold the start of the fall) and over the 100k steps from it.  A run that never
falls below half its best has no collapse.

train.csv and checkpoint.pt are not committed (they are large), so the figures go to ``--csv``
(committed, and quoted by README "Results"); a folder without them is reported and skipped.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

WINDOW = 10_000
BEFORE = 40_000            # the steps before the collapse window's predecessor, which may hold the start of the fall
AFTER = 100_000
ACTOR_CRITIC = ("a2c", "h-a2c", "ppo", "h-ppo", "pbrs-ppo")
FIELDS = ("run", "conv_off", "body_off", "value_sd", "logits_sd", "greedy", "best", "collapse_step",
          "ret_before", "ret_after", "ent_before", "ent_after", "ev_before", "ev_after", "kl_before", "kl_after")


def health(agent, obs: torch.Tensor) -> dict:
    """How much of the network still depends on its input, on the batch ``obs``."""
    with torch.no_grad():
        body = agent.body
        conv = body.conv(obs.permute(0, 3, 1, 2).float() / 255.0) if hasattr(body, "conv") else None
        h = body(obs)
        logits, value = agent(obs)
    return {"conv_off": float(((conv > 0).sum(0) == 0).float().mean()) if conv is not None else float("nan"),
            "body_off": float(((h > 0).sum(0) == 0).float().mean()),
            "value_sd": float(value.std()), "logits_sd": float(logits.std(0).mean()),
            "greedy": np.bincount(logits.argmax(1).numpy(), minlength=logits.shape[1]).tolist()}


def probe_observations(task, n_envs: int = 8, steps: int = 200, seed: int = 12345) -> tuple[np.ndarray, object]:
    """(observations, the env's spaces) from uniformly random play, the same for every run."""
    from runkeeper.envs import make_vector_env
    envs = make_vector_env(task, n_envs, seed, train=False)
    rng = np.random.default_rng(seed)
    obs, _ = envs.reset(seed=seed)
    seen = []
    for _ in range(steps):
        seen.append(obs)
        obs, *_ = envs.step(rng.integers(0, envs.single_action_space.n, size=n_envs))
    spaces = (envs.single_observation_space, envs.single_action_space)
    envs.close()
    return np.concatenate(seen), spaces


def collapse(step: np.ndarray, ret: np.ndarray, ent: np.ndarray, ev: np.ndarray, kl: np.ndarray) -> dict:
    """The collapse of a training curve (module docstring); NaN fields where there is none."""
    edges = np.arange(0, step.max() + WINDOW, WINDOW)
    def mean_in(x, a, b):
        m = (step >= a) & (step < b) & np.isfinite(x)
        return float(x[m].mean()) if m.any() else float("nan")
    means = np.array([mean_in(ret, a, a + WINDOW) for a in edges])
    best = int(np.nanargmax(means))
    out = {"best": float(means[best]), "collapse_step": float("nan")}
    later = [i for i in range(best + 1, len(edges)) if means[i] < means[best] / 2]
    for k in ("ret", "ent", "ev", "kl"):
        out[f"{k}_before"] = out[f"{k}_after"] = float("nan")
    if later:
        at = edges[later[0]]
        out["collapse_step"] = float(at)
        for k, x in (("ret", ret), ("ent", ent), ("ev", ev), ("kl", kl)):
            out[f"{k}_before"], out[f"{k}_after"] = mean_in(x, at - BEFORE - WINDOW, at - WINDOW), mean_in(x, at, at + AFTER)
    return out


def train_curve(folder: Path) -> tuple[np.ndarray, ...]:
    rows = list(csv.DictReader((folder / "train.csv").open()))
    def col(name):
        return np.array([float(r[name]) if r.get(name) not in (None, "", "nan") else np.nan for r in rows])
    return (col("step"), col("episode_return"), col("entropy"), col("explained_variance"),
            col("kl_biased_vs_base") if rows and "kl_biased_vs_base" in rows[0] else np.full(len(rows), np.nan))


def inspect(folder: Path, cache: dict) -> dict | None:
    from predicates import registry
    from runkeeper.envs import obs_tensor
    from runkeeper.networks import ActorCritic
    if not (folder / "checkpoint.pt").exists() or not (folder / "train.csv").exists():
        print(f"{folder}: no checkpoint.pt or train.csv here; skipped")
        return None
    args = json.loads((folder / "config.json").read_text())["args"]
    if args["algo"] not in ACTOR_CRITIC:
        print(f"{folder}: {args['algo']} is not an actor-critic run; skipped")
        return None
    task = registry.get_task(args["env"])
    if args["env"] not in cache:
        cache[args["env"]] = probe_observations(task)
    obs, (obs_space, act_space) = cache[args["env"]]
    agent = ActorCritic(obs_space, act_space, task.network)
    agent.load_state_dict(torch.load(folder / "checkpoint.pt", weights_only=False)["parts"]["agent"])
    row = {"run": f"{args['algo']}{'+' + args['tag'] if args.get('tag') else ''}/seed{args['seed']}",
           **health(agent.eval(), obs_tensor(obs, "cpu")), **collapse(*train_curve(folder))}
    row["greedy"] = " ".join(map(str, row["greedy"]))
    return row


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--csv", type=Path, default=None, help="also write the rows here")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    cache: dict = {}
    rows = [r for r in (inspect(f, cache) for f in a.folders) if r is not None]
    for r in rows:
        print(f"{r['run']:22s} conv off {r['conv_off']:.2f}  body off {r['body_off']:.2f}  value sd {r['value_sd']:.4f}  "
              f"logits sd {r['logits_sd']:.4f}  greedy acts [{r['greedy']}]  best window {r['best']:.3f}"
              + (f"; collapse at {r['collapse_step']:.0f}: return {r['ret_before']:.3f} -> {r['ret_after']:.3f}, "
                 f"entropy {r['ent_before']:.3f} -> {r['ent_after']:.3f}, explained variance "
                 f"{r['ev_before']:.3f} -> {r['ev_after']:.3f}" if np.isfinite(r["collapse_step"]) else "; no collapse"))
    if a.csv and rows:
        a.csv.parent.mkdir(parents=True, exist_ok=True)
        with a.csv.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
