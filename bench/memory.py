#!/usr/bin/env python
"""Peak memory (RSS) of our runs (issue 8, item 4).

    python bench/memory.py                        # every case below, each in its own process
    python bench/memory.py --cases dqn-Pong-RAM-full
    python bench/memory.py --smoke                # tiny budgets: checks that the script starts

Each case is one child process (``python bench/memory.py --child ...``) that trains a few hundred
agent steps with the algorithm's paper configuration (our defaults, Sec. IV-D); the parent reads
the child's peak resident set size from ``os.wait4`` (``ru_maxrss``, the kernel's high-water mark).

* ``dqn-Pong-RAM-full`` / ``h-dqn-Pong-RAM-full``: DQN with the paper's 5e5-transition replay
  *filled synthetically*: the replay's arrays are written end to end before training starts (every
  page resident, as after 5e5 steps), instead of a 5e5-step run.  The HP extras of h-dqn (raw reward,
  Phi(s), Phi(s'), violation per transition) and the hashed memory's table are included.
* ``<algo>-<largest task>``: each H-variant (the superset of its base) on its largest task -- the
  largest observations: CoinRun (64x64x3 images) for the discrete algorithms, BipedalWalker-v3 for
  SAC -- for a few hundred steps.  Their replay arrays are allocated but untouched beyond those steps
  (the kernel maps pages on first write), so the figure is the footprint of the process, not of a
  full replay; the full replay's size is printed beside it where the run reports it.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
os.environ.setdefault("OMP_NUM_THREADS", "1")      # before numpy loads its BLAS: one thread
sys.path.insert(0, HERE)

# name -> (algorithm, task, agent steps, fill the replay, extra flags)
CASES = {
    "python+torch+env": ("none", "Pong-RAM", 0, False, []),            # the floor: imports and one env
    "dqn-Pong-RAM-full": ("dqn", "Pong-RAM", 300, True, ["--learning-starts", "100"]),
    "h-dqn-Pong-RAM-full": ("h-dqn", "Pong-RAM", 300, True, ["--learning-starts", "100"]),
    "h-dqn-CoinRun": ("h-dqn", "CoinRun", 300, False, ["--learning-starts", "100"]),
    "h-ppo-CoinRun": ("h-ppo", "CoinRun", 2048, False, []),             # one update: 16 envs x 128 steps
    "h-a2c-CoinRun": ("h-a2c", "CoinRun", 400, False, []),
    "rnd-ppo-CoinRun": ("rnd-ppo", "CoinRun", 2048, False, []),
    "h-sac-BipedalWalker": ("h-sac", "BipedalWalker-v3", 400, False, ["--learning-starts", "100"]),
}
SMOKE = {"dqn-Pong-RAM-full": ("dqn", "CartPole-v1", 150, True, ["--learning-starts", "50", "--buffer-size", "5000"])}


def child(algo: str, env: str, steps: int, fill: bool, extra: list[str]) -> None:
    """Runs inside the child process: train (or, for ``none``, only import and make one env)."""
    from throughput import our_run_args
    if algo == "none":
        import torch  # noqa: F401
        from predicates.registry import get_task
        get_task(env).make_env(train=True).reset(seed=0)
        print(json.dumps({}))
        return
    module, args, task = our_run_args(algo, env, 0, steps, extra)
    info = {}
    if fill:
        import numpy as np
        from runkeeper import replay
        original = replay.ReplayBuffer.__init__

        def filled(self, *a, **kw):                     # write every array end to end: all pages resident
            original(self, *a, **kw)
            rng = np.random.default_rng(0)
            for i in range(0, len(self.obs), 4096):        # in chunks: no full-size temporary array
                chunk = self.obs[i:i + 4096]
                chunk[...] = rng.integers(0, 256, size=chunk.shape, dtype=np.uint8) \
                    if chunk.dtype == np.uint8 else rng.standard_normal(chunk.shape)
            for arr in (self.actions, self.rewards, self.terminated, self.truncated, *self.extras.values()):
                arr.fill(1)
            info["replay_mb_filled"] = round(self.nbytes / 2 ** 20, 1)
            info["replay_rows"] = self.rows * self.n

        replay.ReplayBuffer.__init__ = filled            # the one buffer of DQN and SAC
    summary = module.train(args, task)
    info.update({k: summary[k] for k in ("replay_mb", "budget_used") if k in summary})
    info["buffer_size"] = getattr(args, "buffer_size", None)
    print(json.dumps(info))


def measure(name: str, spec) -> dict:
    algo, env, steps, fill, extra = spec
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps([algo, env, steps, fill, extra])]
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0); err.seek(0)
        text, errors = out.read().decode(), err.read().decode()
    if proc.returncode != 0:
        return {"error": (errors.strip().splitlines() or ["?"])[-1]}
    lines = [ln for ln in text.splitlines() if ln.startswith("{")]
    result = json.loads(lines[-1]) if lines else {}
    result["peak_rss_mb"] = round(usage.ru_maxrss / 1024, 1)          # Linux: kilobytes
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    p.add_argument("--json", default="", help="also write the figures to this JSON file")
    p.add_argument("--smoke", action="store_true", help="one tiny case: checks the script starts")
    p.add_argument("--child", default="", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        child(*json.loads(a.child))
        return 0
    from throughput import print_machine
    table = SMOKE if a.smoke else CASES
    names = list(SMOKE) if a.smoke else [c for c in a.cases.split(",") if c]
    for c in names:
        if c not in table:
            p.error(f"--cases: unknown case {c!r}; choose from {', '.join(table)}")
    m = print_machine("peak RSS per run (each case in its own process; os.wait4 ru_maxrss)")
    print(f"{'case':<22} {'task':<18} {'steps':>6} {'peak RSS MiB':>13}  notes")
    results = {"machine": m, "cases": {}}
    for name in names:
        algo, env, steps, fill, extra = table[name]
        r = measure(name, table[name])
        results["cases"][name] = r
        if "error" in r:
            print(f"{name:<22} {env:<18} {steps:>6} {'failed':>13}  {r['error'][:100]}")
            continue
        notes = []
        if "replay_mb_filled" in r:
            notes.append(f"replay filled: {r['replay_rows']:,} transitions, {r['replay_mb_filled']} MiB of arrays")
        elif r.get("replay_mb") is not None:
            notes.append(f"replay arrays {r['replay_mb']:,} MiB allocated for {r.get('buffer_size'):,} transitions;"
                         f" only the {steps} written are resident")
        print(f"{name:<22} {env:<18} {steps:>6} {r['peak_rss_mb']:>13,.1f}  {'; '.join(notes)}")
        sys.stdout.flush()
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
