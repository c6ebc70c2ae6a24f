"""Where the H-variant's extra time goes, call by call, timed inside real runs (issue 19).

    python bench/calls.py                         # dqn-Pong and a2c-DoorKey8 (the two paper pairs over 5 %)
    python bench/calls.py --cases dqn-MsPacman    # any case of bench/overhead.py

For each case the base and the H-variant at matched play (beta0 = lambda = 1e-9, as
``overhead.py --matched``) each run once untimed, then once with the functions below wrapped by a
CPU clock (``time.thread_time_ns``): the learner's lines that differ between the two (the shaping,
the selection, the replay's extra fields, the KL of pi' against pi), the hook's two calls, and
inside them the compiled path's stages.  Each row gives the calls per agent step and the CPU
microseconds per call in the base and in the H run, and what the function costs per agent step in
the H run.  Indented rows run inside the row above them, so the column does not add up; the last
row is the whole run's CPU time per agent step.

What it shows (bench/README.md): inside a run a small call costs several times what it costs in a
tight loop (the update between two decisions evicts numpy's and numba's code and data from the
caches), so the prior's price is set by how many distinct calls it makes, and for image frames by
how often it streams its projection matrix.  The wrappers add about 0.3 us a call.
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")      # before numpy loads its BLAS: one thread
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import torch  # noqa: E402

torch.set_num_threads(1)                           # one torch thread, as every run here

from overhead import CASES  # noqa: E402
from throughput import chosen_cases, print_machine, run_ours  # noqa: E402

SMOKE = {"dqn-CartPole": 300, "a2c-CartPole": 400}

# (label, module path, attribute path, depth): depth 1 runs inside a depth-0 row, 2 inside a 1
WRAPPED = (
    ("select_actions", "algorithms.dqn", "select_actions", 0),
    ("kl_biased_vs_base", "hp_hr.step", "kl_biased_vs_base", 0),
    ("shaped_reward (dqn)", "algorithms.dqn", "shaped_reward", 0),
    ("shaped_reward (a2c)", "algorithms.a2c", "shaped_reward", 0),
    ("ReplayBuffer.add", "runkeeper.replay", "ReplayBuffer.add", 0),
    ("ReplayBuffer.sample", "runkeeper.replay", "ReplayBuffer.sample", 0),
    ("PriorHook.scores", "hp_hr.hooks", "PriorHook.scores", 0),
    ("projections (also updates)", "hp_hr.speed.fast", "CompiledPath.projections", 1),
    ("frame projections", "hp_hr.speed.fast", "CompiledPath._frame_projections", 2),
    ("kernels.decide_discrete", "hp_hr.speed.fast", "kernels.decide_discrete", 1),
    ("HeuristicPrior.score", "hp_hr.prior", "HeuristicPrior.score", 1),
    ("PriorHook.observe", "hp_hr.hooks", "PriorHook.observe", 0),
    ("codes_for_update", "hp_hr.speed.fast", "CompiledPath.codes_for_update", 1),
    ("kernels.update_table", "hp_hr.speed.fast", "kernels.update_table", 1),
)


class Clocks:
    """Wraps the functions of ``WRAPPED`` (once per process) and adds up their calls and CPU time."""

    def __init__(self):
        import importlib
        self.ns, self.calls = collections.Counter(), collections.Counter()
        for label, module, attr, _ in WRAPPED:
            owner = importlib.import_module(module)
            *path, name = attr.split(".")
            for p in path:
                owner = getattr(owner, p)
            setattr(owner, name, self._timed(label, getattr(owner, name)))

    def _timed(self, label, fn):
        ns, calls, clock = self.ns, self.calls, time.thread_time_ns

        def timed(*a, **kw):
            t0 = clock()
            try:
                return fn(*a, **kw)
            finally:
                ns[label] += clock() - t0
                calls[label] += 1
        return timed

    def reset(self) -> None:
        self.ns.clear()
        self.calls.clear()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", default="dqn-Pong,a2c-DoorKey8", help=f"comma-separated, from {', '.join(CASES)}")
    p.add_argument("--scale", type=float, default=1.0, help="multiply every budget")
    p.add_argument("--smoke", action="store_true", help="tiny CartPole runs: check that the script runs")
    a = p.parse_args(argv)
    names = list(SMOKE) if a.smoke else chosen_cases(p, a.cases, CASES)
    print_machine("H-variant's calls: CPU us per call inside real runs, base vs H at matched play")
    clocks = Clocks()
    for name in names:
        algo, env, steps, _, extra = CASES[name]
        steps = SMOKE[name] if a.smoke else max(int(steps * a.scale), 2048 if algo == "ppo" else 1)
        extra = extra + (["--learning-starts", "100"] if a.smoke and algo == "dqn" else [])
        result = {}
        for side, algo_name, more in (("base", algo, []), ("h", "h-" + algo, ["--beta0", "1e-9", "--lam", "1e-9"])):
            run_ours(algo_name, env, 0, min(steps, 2000), extra + more)          # untimed: imports, compilation
            clocks.reset()
            run = run_ours(algo_name, env, 0, steps, extra + more)
            result[side] = (run["cpu_seconds"], dict(clocks.ns), dict(clocks.calls), run["steps"])
        print(f"\n{name}: {algo} / h-{algo} on {env}, {steps:,} agent steps")
        print(f"  {'function':<30} {'calls/step':>10} {'base us/call':>13} {'H us/call':>10} {'H us/step':>10}")
        (b_cpu, b_ns, b_calls, b_steps), (h_cpu, h_ns, h_calls, h_steps) = result["base"], result["h"]
        for label, _, _, depth in WRAPPED:
            if label not in h_calls and label not in b_calls:
                continue
            base = f"{b_ns[label] / b_calls[label] / 1e3:.2f}" if b_calls.get(label) else "-"
            hc = h_calls.get(label, 0)
            h_call = f"{h_ns[label] / hc / 1e3:.2f}" if hc else "-"
            print(f"  {'  ' * depth + label:<30} {hc / h_steps:>10.3f} {base:>13} {h_call:>10} "
                  f"{h_ns.get(label, 0) / h_steps / 1e3:>10.2f}")
        print(f"  {'the whole run, CPU us/step':<30} {'':>10} {1e6 * b_cpu / b_steps:>13.1f} {'':>10} "
              f"{1e6 * h_cpu / h_steps:>10.1f}   (H/base - 1: {100 * (h_cpu / h_steps / (b_cpu / b_steps) - 1):.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
