#!/usr/bin/env python
"""Training throughput of our single files against Stable-Baselines3, side by side (issue 8, item 1).

    python bench/throughput.py                        # the four cases below, 3 A/B pairs each
    python bench/throughput.py --pairs 5 --cases ppo-CartPole,dqn-Pong-RAM
    python bench/throughput.py --smoke                # tiny budgets: checks that the script starts
    python bench/throughput.py --cases ppo-CartPole --profile   # and where each side spends its time

Cases: PPO on CartPole-v1, DQN on CartPole-v1 and on Pong-RAM, SAC on Pendulum-v1.  Both sides get
the *same* hyperparameters (SB3's are built from our resolved ``Args``, see ``sb3_model``), the same
number of envs, the same env (our task's wrappers; SB3 gets it without our predicate wrapper), the
same budget and one torch thread.  Runs alternate A B A B (same seed within a pair) so that drift in
the machine's speed cancels; the script prints steps/s of each side and the ratio ours/SB3, median
and range over the pairs.

What is timed:
* ours: ``train(args, task)`` in this process, from ``Run.start()`` (right before the first reset) to
  ``Run.finish`` (the summary's ``wall_s``), *minus* the time spent in evaluation (``Run.evaluate`` is
  wrapped and timed here; evaluation is set to its minimum: ``--eval-every`` = budget,
  ``--eval-episodes 1``, so it runs at step 0 and at the end).  With ``--quiet --no-audit
  --no-early-stop --checkpoint-every 0``.  Included: the predicate wrapper on every env step,
  run.track, the CSV logging.
* SB3: ``model.learn(total_timesteps)`` (model construction excluded; SB3 does no evaluation
  unless asked), with its Monitor wrapper.
steps/s = agent steps actually used / timed seconds, where the seconds are the process's CPU time
(``time.process_time``, one torch thread: it does not count the time other jobs on a shared machine
take from us); the wall-clock ratio is printed beside it.

Shared helpers (machine description, building our runs, timing) live here and are imported by
bench/overhead.py, bench/parity.py and bench/memory.py.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import gc
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

# =============================================================================================
# Shared helpers
# =============================================================================================


def machine() -> dict:
    """Where and when the figures were taken: for the README table."""
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        commit += "+dirty" if dirty else ""
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    try:
        import stable_baselines3
        sb3 = stable_baselines3.__version__
    except ImportError:
        sb3 = "not installed"
    return {"date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "commit": commit,
            "cores": os.cpu_count(), "cpu": model, "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "sb3": sb3, "loadavg": [round(x, 2) for x in os.getloadavg()]}


def chosen_cases(parser: argparse.ArgumentParser, text: str, known) -> list[str]:
    """The comma-separated ``--cases`` of a benchmark, each checked against ``known`` (one line and
    exit 2 for a case that is not there)."""
    names = [c for c in text.split(",") if c]
    for c in names:
        if c not in known:
            parser.error(f"--cases: unknown case {c!r}; choose from {', '.join(known)}")
    return names


def print_machine(title: str) -> dict:
    m = machine()
    print(f"# {title}")
    print(f"# {m['date']}  commit {m['commit']}  {m['cores']} cores  {m['cpu']}  torch {m['torch']} "
          f"({m['torch_threads']} thread)  SB3 {m['sb3']}  load average {m['loadavg']}")
    print(f"# command: python {' '.join(sys.argv)}")
    sys.stdout.flush()
    return m


class EvalClock:
    """Wraps ``runkeeper.runlog.Run``'s ``evaluate`` (so that the time spent in evaluation can be
    subtracted) and its ``start``/``finish`` (so that CPU time covers the same window as the
    summary's ``wall_s``: the first reset to the end)."""

    seconds = 0.0          # wall-clock in evaluation
    cpu_seconds = 0.0      # CPU time of this process (time.process_time) in evaluation
    cpu_start = cpu_end = 0.0
    _installed = False

    @classmethod
    def install(cls) -> None:
        if cls._installed:
            return
        from runkeeper import runlog
        original = runlog.Run.evaluate

        def timed(self, policy, *a, **kw):
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return original(self, policy, *a, **kw)
            finally:
                cls.seconds += time.perf_counter() - t0
                cls.cpu_seconds += time.process_time() - c0

        start, finish = runlog.Run.start, runlog.Run.finish

        def timed_start(self):
            cls.cpu_start = time.process_time()
            return start(self)

        def timed_finish(self, *a, **kw):
            cls.cpu_end = time.process_time()
            return finish(self, *a, **kw)

        runlog.Run.evaluate, runlog.Run.start, runlog.Run.finish = timed, timed_start, timed_finish
        cls._installed = True


def our_run_args(algo: str, env: str, seed: int, total: int, extra: list[str] | None = None,
                 out: str | None = None):
    """(module, resolved Args, task) exactly as ``run.py`` builds them, with evaluation, logging
    extras and checkpoints turned down to a minimum so that training is what runs."""
    from run import resolve_task
    from runkeeper.cli import add_dataclass_args, from_namespace, resolve
    from predicates.registry import get_task
    from run import ALGOS
    module = importlib.import_module(ALGOS[algo])
    parser = argparse.ArgumentParser()
    add_dataclass_args(parser, module.Args)
    argv = ["--algo", algo, "--env", env, "--seed", str(seed), "--total-steps", str(total),
            "--eval-every", str(total), "--eval-episodes", "1", "--quiet", "--no-audit", "--no-early-stop",
            "--checkpoint-every", "0", "--out", out or tempfile.mkdtemp(prefix="hphr-bench-"),
            "--fresh", "--fast-prior", *(extra or [])]        # the prior's compiled path, as grids run it
    args = from_namespace(module.Args, parser.parse_args(argv))
    task = resolve_task(args, get_task(env))
    args = resolve(args, task)
    if hasattr(module, "validate"):
        module.validate(args, task)
    return module, args, task


def run_ours(algo: str, env: str, seed: int, total: int, extra: list[str] | None = None,
             out: str | None = None) -> dict:
    """Train once in this process; returns steps, timed seconds (training only), eval seconds, summary."""
    EvalClock.install()
    module, args, task = our_run_args(algo, env, seed, total, extra, out)
    gc.collect()
    EvalClock.seconds = EvalClock.cpu_seconds = 0.0
    summary = module.train(args, task)
    cpu = EvalClock.cpu_end - EvalClock.cpu_start - EvalClock.cpu_seconds
    ev = EvalClock.seconds
    timed = summary["wall_s"] - ev
    steps = summary["budget_used"]
    return {"steps": steps, "seconds": timed, "cpu_seconds": cpu, "eval_seconds": ev, "summary": summary,
            "sps": steps / max(timed, 1e-9), "cpu_sps": steps / max(cpu, 1e-9)}


def median_range(values) -> str:
    v = np.asarray(values, dtype=np.float64)
    return f"{np.median(v):.2f} [{v.min():.2f}, {v.max():.2f}]"


# =============================================================================================
# Stable-Baselines3 with our hyperparameters
# =============================================================================================

def _sb3_extractor():
    """SB3 features extractor = our shared MLP backbone ([256, 256] ReLU), so that SB3's PPO/A2C have
    the same network as ours (one trunk, linear pi and V heads); SB3's ``net_arch`` alone can only
    build two separate towers."""
    import torch.nn as nn
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class SharedMLP(BaseFeaturesExtractor):
        def __init__(self, observation_space, hidden: int = 256):
            super().__init__(observation_space, features_dim=hidden)
            d = int(np.prod(observation_space.shape))
            self.net = nn.Sequential(nn.Flatten(), nn.Linear(d, hidden), nn.ReLU(),
                                     nn.Linear(hidden, hidden), nn.ReLU())

        def forward(self, obs):
            return self.net(obs.float())

    return SharedMLP


def sb3_vec_env(task, n: int):
    """n copies of our task's env (its wrappers, reward clip on Atari) without the predicate wrapper,
    each in SB3's Monitor, in SB3's DummyVecEnv."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv
    return DummyVecEnv([lambda: Monitor(task.make_env(train=True, with_predicates=False)) for _ in range(n)])


def sb3_model(algo: str, args, task, seed: int):
    """An SB3 model with the hyperparameters of our resolved ``args`` (see the README for what
    differs where SB3 has no such option)."""
    import torch.nn as nn
    from stable_baselines3 import A2C, DQN, PPO, SAC
    base = algo.split("-")[-1]
    common = dict(seed=seed, device="cpu", verbose=0)
    if base == "ppo":
        n = args.num_envs
        lr0 = args.learning_rate
        lr = (lambda progress: lr0 * progress) if args.anneal_lr else lr0
        return PPO("MlpPolicy", sb3_vec_env(task, n), learning_rate=lr, n_steps=args.steps_per_update // n,
                   batch_size=args.minibatch_size, n_epochs=args.update_epochs, gamma=args.gamma,
                   gae_lambda=args.gae_lambda, clip_range=args.clip_coef,
                   clip_range_vf=args.clip_coef if args.clip_vloss else None, normalize_advantage=args.norm_adv,
                   ent_coef=args.ent_coef, vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm,
                   policy_kwargs=dict(features_extractor_class=_sb3_extractor(), net_arch=dict(pi=[], vf=[]),
                                      activation_fn=nn.ReLU, optimizer_kwargs=dict(eps=args.adam_eps)),
                   **common)
    if base == "a2c":
        return A2C("MlpPolicy", sb3_vec_env(task, args.num_envs), learning_rate=args.learning_rate,
                   n_steps=args.num_steps, gamma=args.gamma, gae_lambda=args.gae_lambda, ent_coef=args.ent_coef,
                   vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm, use_rms_prop=False,
                   normalize_advantage=False,
                   policy_kwargs=dict(features_extractor_class=_sb3_extractor(), net_arch=dict(pi=[], vf=[]),
                                      activation_fn=nn.ReLU, optimizer_class=torch.optim.Adam,
                                      optimizer_kwargs=dict(eps=1e-8)),
                   **common)
    if base == "dqn":
        return DQN("MlpPolicy", sb3_vec_env(task, args.num_envs), learning_rate=args.learning_rate,
                   buffer_size=args.buffer_size, learning_starts=args.learning_starts, batch_size=args.batch_size,
                   tau=1.0, gamma=args.gamma, train_freq=args.train_freq, gradient_steps=1,
                   target_update_interval=args.target_update,
                   exploration_fraction=args.epsilon_steps / args.total_steps,
                   exploration_initial_eps=args.start_e, exploration_final_eps=args.end_e,
                   max_grad_norm=args.max_grad_norm,
                   policy_kwargs=dict(net_arch=[256, 256], activation_fn=nn.ReLU,
                                      optimizer_kwargs=dict(betas=(args.adam_beta1, args.adam_beta2),
                                                            weight_decay=args.weight_decay)),
                   **common)
    if base == "sac":
        return SAC("MlpPolicy", sb3_vec_env(task, args.num_envs), learning_rate=args.learning_rate,
                   buffer_size=args.buffer_size, learning_starts=args.learning_starts, batch_size=args.batch_size,
                   tau=args.tau, gamma=args.gamma, train_freq=1, gradient_steps=args.updates_per_step,
                   ent_coef=f"auto_{args.alpha_init}" if args.autotune else args.alpha_init,
                   target_entropy="auto", policy_kwargs=dict(net_arch=[256, 256], activation_fn=nn.ReLU),
                   **common)
    raise ValueError(f"no SB3 counterpart for {algo}")


def run_sb3(algo: str, args, task, seed: int, total: int) -> dict:
    """Build the SB3 model (not timed), then time ``learn``."""
    model = sb3_model(algo, args, task, seed)
    gc.collect()
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=total, progress_bar=False)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = int(model.num_timesteps)
    model.get_env().close()
    return {"steps": steps, "seconds": dt, "cpu_seconds": cpu, "sps": steps / max(dt, 1e-9),
            "cpu_sps": steps / max(cpu, 1e-9), "model": model}


# =============================================================================================
# The benchmark
# =============================================================================================

@dataclass
class Case:
    algo: str
    env: str
    steps: int
    extra: list[str] = field(default_factory=list)         # our flags (SB3 reads the resolved Args)
    smoke_steps: int = 0
    smoke_extra: list[str] = field(default_factory=list)


CASES = {
    # 16 envs x 128 steps = 2048 per update (our defaults); a multiple of 2048 so both use whole updates
    "ppo-CartPole": Case("ppo", "CartPole-v1", 20 * 2048, smoke_steps=256,
                         smoke_extra=["--num-envs", "4", "--steps-per-update", "128"]),
    # warm-start 5e3 (our default), so the budget is mostly updates: one per 4 steps, batch 32
    "dqn-CartPole": Case("dqn", "CartPole-v1", 25_000, smoke_steps=400, smoke_extra=["--learning-starts", "200"]),
    "dqn-Pong-RAM": Case("dqn", "Pong-RAM", 20_000, smoke_steps=300, smoke_extra=["--learning-starts", "200"]),
    # not in the default list: epsilon fixed at 0.05 and a short warm-start, so that SB3 too runs Q at
    # (almost) every step, as ours always does (Alg. 1 l.5's Boltzmann branch needs Q): this isolates
    # the per-step machinery from that difference of the algorithm
    "dqn-CartPole-eps0.05": Case("dqn", "CartPole-v1", 25_000,
                                 extra=["--start-e", "0.05", "--end-e", "0.05", "--learning-starts", "500"],
                                 smoke_steps=400, smoke_extra=["--learning-starts", "200"]),
    # 5e3 uniform warm-start steps, then one update per step with batch 256
    "sac-Pendulum": Case("sac", "Pendulum-v1", 9_000, smoke_steps=300, smoke_extra=["--learning-starts", "150"]),
}


DEFAULT_CASES = ("ppo-CartPole", "dqn-CartPole", "dqn-Pong-RAM", "sac-Pendulum")


def profile_call(label: str, fn, top: int = 15) -> str:
    """cProfile ``fn()``; the ``top`` functions by own time, as text (where the time goes)."""
    import cProfile
    import pstats
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    stats = pstats.Stats(prof)
    rows = sorted(((tt, ct, nc, f"{os.path.basename(f)}:{line}({name})")
                   for (f, line, name), (cc, nc, tt, ct, callers) in stats.stats.items()), reverse=True)
    lines = [f"  profile of {label}: total {stats.total_tt:.2f} s (under the profiler)",
             f"  {'own s':>7} {'cum s':>7} {'calls':>8}  function"]
    lines += [f"  {tt:>7.2f} {ct:>7.2f} {nc:>8}  {name}" for tt, ct, nc, name in rows[:top]]
    return "\n".join(lines)


def task_of(env: str):
    from predicates.registry import get_task
    return get_task(env)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(DEFAULT_CASES), help=f"comma-separated, from {', '.join(CASES)}")
    p.add_argument("--pairs", type=int, default=3, help="A/B pairs per case (ours, SB3, ours, SB3, ...)")
    p.add_argument("--scale", type=float, default=1.0, help="multiply every case's budget")
    p.add_argument("--json", default="", help="also write the figures to this JSON file")
    p.add_argument("--profile", action="store_true", help="after each case, cProfile one run of each side")
    p.add_argument("--smoke", action="store_true", help="tiny budgets, one pair: checks the script starts")
    a = p.parse_args(argv)
    names = chosen_cases(p, a.cases, CASES)
    if a.smoke:
        a.pairs = 1
        names = [c for c in names if "Pong" not in c]          # ALE start-up is slow; CI checks the rest
    m = print_machine("throughput: ours vs Stable-Baselines3, steps/s of training (alternating A B A B)")
    print("# steps/s per CPU second of the process (time.process_time: robust to other jobs on the machine);"
          " the wall-clock ratio beside it")
    print(f"{'case':<14} {'steps':>7} {'ours steps/s':>13} {'SB3 steps/s':>12} {'ours/SB3 CPU median [range]':>28}"
          f" {'ours/SB3 wall median [range]':>29}")
    results = {"machine": m, "cases": {}}
    with tempfile.TemporaryDirectory(prefix="hphr-throughput-") as out:
        for name in names:
            case = CASES[name]
            steps = case.smoke_steps if a.smoke else int(case.steps * a.scale)
            extra = case.extra + (case.smoke_extra if a.smoke else [])
            ours, sb3, ratios, wall_ratios = [], [], [], []
            # not timed: one tiny run of each side first, so that lazy imports and first-call
            # set-up (torch, SB3, the env) are not charged to whichever side goes first
            if not a.smoke:
                warm = case.smoke_extra
                run_ours(case.algo, case.env, 0, case.smoke_steps, warm, out)
                run_sb3(case.algo, our_run_args(case.algo, case.env, 0, case.smoke_steps, warm, out)[1],
                        task_of(case.env), 0, case.smoke_steps)
            for pair in range(a.pairs):
                o = run_ours(case.algo, case.env, pair, steps, extra, out)
                _, args, task = our_run_args(case.algo, case.env, pair, steps, extra, out)
                s = run_sb3(case.algo, args, task, pair, steps)
                ours.append(o["cpu_sps"]); sb3.append(s["cpu_sps"]); ratios.append(o["cpu_sps"] / s["cpu_sps"])
                wall_ratios.append(o["sps"] / s["sps"])
            print(f"{name:<14} {steps:>7,} {np.median(ours):>13,.0f} {np.median(sb3):>12,.0f} "
                  f"{median_range(ratios):>28} {median_range(wall_ratios):>29}")
            sys.stdout.flush()
            results["cases"][name] = {"steps": steps, "ours_cpu_sps": ours, "sb3_cpu_sps": sb3,
                                      "ratio_cpu": ratios, "ratio_wall": wall_ratios}
            if a.profile:
                _, args, task = our_run_args(case.algo, case.env, 0, steps, extra, out)
                print(profile_call(f"ours, {name}", lambda: run_ours(case.algo, case.env, 0, steps, extra, out)))
                print(profile_call(f"SB3, {name}", lambda: run_sb3(case.algo, args, task, 0, steps)))
                sys.stdout.flush()
    print(f"# load average at the end {[round(x, 2) for x in os.getloadavg()]}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
