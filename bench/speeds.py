"""CPU cost of every (task, algorithm) the paper's protocol runs, measured on this machine, for the
estimates that ``run.py --protocol paper --dry-run`` prints.

    python bench/speeds.py                    # every pair of --protocol paper (about 40 min of CPU)
    python bench/speeds.py --protocol small   # the pairs of the reduced-budget replication
    python bench/speeds.py --tasks CartPole-v1 --algos ppo,h-ppo --steps 4096

Each pair runs once, in a child process of its own, for ``--steps`` agent steps (DQN and SAC with a
short warm-start so that their updates are in the measurement) and one evaluation of
``--eval-episodes`` episodes of the untrained policy.  The child measures CPU time
(``time.process_time``, one torch thread), which is what a run costs whatever else the machine is
doing, split into training and evaluation:

    train_cpu_s_per_step     CPU seconds per agent step of training (acting, stepping, updating)
    eval_cpu_s_per_episode   CPU seconds per evaluation episode of the untrained policy (the
                             estimate's guess for every evaluation: trained policies may live
                             shorter or longer)

The results go to protocol/speeds.json with the commit, date and machine; protocol/cost.py turns
them into CPU-hours per run.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "protocol" / "speeds.json"


def child(algo: str, env: str, steps: int, episodes: int) -> dict:
    """Runs inside the child process: one short run, CPU time split into training and evaluation."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import tempfile

    import torch
    torch.set_num_threads(1)
    import run as entry
    from runkeeper.runlog import Run
    stats = {"eval_cpu": 0.0}
    real_evaluate = Run.evaluate

    def timed_evaluate(self, policy, *a, **kw):
        t0 = time.process_time()
        result = real_evaluate(self, policy, *a, **kw)        # (returns, env steps)
        stats["eval_cpu"] += time.process_time() - t0
        return result

    Run.evaluate = timed_evaluate
    extra = []
    if algo in ("dqn", "h-dqn"):
        extra = ["--learning-starts", str(min(500, steps // 4))]
    if algo in ("sac", "h-sac"):
        extra = ["--learning-starts", str(min(500, steps // 4))]
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["--algo", algo, "--env", env, "--total-steps", str(steps), "--eval-every", str(10 * steps),
                "--eval-episodes", str(episodes), "--out", tmp, "--quiet", "--no-audit", "--checkpoint-every", "0",
                "--no-early-stop", "--fast-prior", *extra]
        t0 = time.process_time()
        code = entry.main(argv)
        total = time.process_time() - t0
        summary = json.loads(next(Path(tmp).rglob("summary.json")).read_text())
    used = int(summary["budget_used"])
    evals = int(summary["evaluations"])
    return {"algo": algo, "task": env, "exit": code, "steps": used, "evaluations": evals, "episodes": episodes,
            "train_cpu_s_per_step": (total - stats["eval_cpu"]) / max(used, 1),
            "eval_cpu_s_per_episode": stats["eval_cpu"] / max(evals * episodes, 1), "cpu_s": total}


def pairs(protocol: str, tasks: list[str] | None, algos: list[str] | None) -> list[tuple[str, str]]:
    """The distinct (task, algorithm) pairs of ``--protocol paper|small`` (an ablation tag runs the
    same code at the same cost, so a pair stands for all its tags)."""
    from protocol.studies import protocol_jobs
    jobs, _ = protocol_jobs(protocol, (0,), (), algos or (), tasks or ())
    return list(dict.fromkeys((j.task, j.algo) for j in jobs))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--protocol", default="paper", choices=["paper", "small"], help="whose pairs to measure")
    p.add_argument("--tasks", default="", help="comma-separated tasks (default: the protocol's)")
    p.add_argument("--algos", default="", help="comma-separated algorithms (default: each task's paper pairs)")
    p.add_argument("--steps", type=int, default=4096, help="agent steps of each measurement")
    p.add_argument("--eval-episodes", type=int, default=2, help="episodes of the one evaluation")
    p.add_argument("--child", default="", help=argparse.SUPPRESS)
    ns = p.parse_args(argv)
    if ns.child:
        algo, env, steps, episodes = json.loads(ns.child)
        print(json.dumps(child(algo, env, steps, episodes)))
        return 0
    todo = pairs(ns.protocol, [t for t in ns.tasks.split(",") if t] or None, [a for a in ns.algos.split(",") if a] or None)
    old = json.loads(OUT.read_text()) if OUT.exists() else {"pairs": {}}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    for task, algo in todo:
        cmd = [sys.executable, __file__, "--child", json.dumps([algo, task, ns.steps, ns.eval_episodes])]
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        line = next((ln for ln in reversed(done.stdout.splitlines()) if ln.startswith("{")), "")
        if done.returncode != 0 or not line:
            print(f"{task:26s} {algo:9s} failed: {(done.stderr.strip().splitlines() or ['?'])[-1]}")
            continue
        r = json.loads(line)
        r.update(commit=commit, date=datetime.date.today().isoformat(), machine=f"{platform.processor() or platform.machine()}, "
                 f"{os.cpu_count()} cores")
        old["pairs"][f"{task}|{algo}"] = r
        print(f"{task:26s} {algo:9s} train {1e3 * r['train_cpu_s_per_step']:7.2f} ms/step  eval "
              f"{r['eval_cpu_s_per_episode']:7.2f} s/episode", flush=True)
        OUT.write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
