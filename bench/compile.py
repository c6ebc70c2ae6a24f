#!/usr/bin/env python
"""torch.compile (CPU inductor) on each algorithm's update step, against eager (issue 19).

    python bench/compile.py                      # the cases below, 5 rounds each
    python bench/compile.py --cases ppo-CartPole --rounds 3
    python bench/compile.py --smoke              # a few calls: checks that the script starts

The update step is bench/floor.py's (``make_parts``): at the case's shapes, each of the
algorithm's losses (forward and loss), then zero_grad, backward and the fused Adam step.  The
compiled side runs the same networks (same seed) with every loss function wrapped in
``torch.compile`` (inductor; its backward is compiled with it by AOTAutograd); the optimizer step
stays eager.  Printed per case: the one-off compile time, eager and compiled CPU ms per update,
and the speed-up eager/compiled as median [range] over rounds that alternate eager, compiled,
eager, compiled (one ratio per round); and how far the compiled side's parameters are from eager's
after the same 5 updates from the same start, with the same random draws (inductor's
``fallback_random``; max |difference|: inductor reorders float sums, so not bit-equal).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch._inductor.config  # noqa: E402

from floor import cpu_per_call, make_parts  # noqa: E402
from throughput import chosen_cases, median_range, our_run_args, print_machine  # noqa: E402

torch.set_num_threads(1)
torch._inductor.config.fallback_random = True       # compiled randn = eager randn, so the parameters compare

# name: (algo, env, our flags): the update shapes of bench/floor.py's cases, and A2C's
CASES = {
    "ppo-CartPole": ("ppo", "CartPole-v1", []),
    "a2c-CartPole": ("a2c", "CartPole-v1", []),
    "dqn-CartPole": ("dqn", "CartPole-v1", ["--learning-starts", "1000"]),
    "sac-Pendulum": ("sac", "Pendulum-v1", ["--learning-starts", "500"]),
    "ppo-DoorKey": ("ppo", "MiniGrid-DoorKey-5x5", []),
}


def params_of(parts) -> list[torch.Tensor]:
    return [p for _, opt in parts.steps for g in opt.param_groups for p in g["params"]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    p.add_argument("--rounds", type=int, default=5, help="eager/compiled rounds per case")
    p.add_argument("--calls", type=int, default=40, help="updates timed per side per round")
    p.add_argument("--smoke", action="store_true", help="one round of a few calls")
    a = p.parse_args(argv)
    names = chosen_cases(p, a.cases, CASES)
    if a.smoke:
        a.rounds, a.calls = 1, 3
    print_machine("torch.compile (inductor, CPU) on the update step vs eager (alternating rounds)")
    print(f"{'case':<14} {'compile s':>9} {'eager ms':>9} {'compiled ms':>11} {'speed-up median [range]':>24} "
          f"{'max |param diff|':>17}")
    for name in names:
        algo, env, extra = CASES[name]
        with tempfile.TemporaryDirectory(prefix="hphr-compile-") as out:
            _, args, task = our_run_args(algo, env, 0, 10_000, extra, out)
        torch.manual_seed(0)
        eager = make_parts(algo, args, task)
        torch.manual_seed(0)
        comp = make_parts(algo, args, task)
        compiled = [torch.compile(fn) for fn, _ in comp.steps]
        # the same updates on both sides from the same start: how close do the parameters stay?
        torch.manual_seed(1)                         # SAC's actor draws noise: the same draws on both sides
        for _ in range(5):
            eager.update()
        torch.manual_seed(1)
        c0 = time.perf_counter()
        comp.update(compiled)                        # first call: dynamo traces, inductor compiles
        compile_s = time.perf_counter() - c0
        for _ in range(4):
            comp.update(compiled)
        diff = max(float((x - y).detach().abs().max()) for x, y in zip(params_of(eager), params_of(comp)))
        t_e, t_c = [], []
        for r in range(a.rounds):
            t_e.append(cpu_per_call(eager.update, a.calls, warm=1))
            t_c.append(cpu_per_call(lambda: comp.update(compiled), a.calls, warm=1))
        t_e, t_c = np.array(t_e), np.array(t_c)
        print(f"{name:<14} {compile_s:>9.1f} {np.median(t_e) * 1e3:>9.3f} {np.median(t_c) * 1e3:>11.3f} "
              f"{median_range(t_e / t_c):>24} {diff:>17.2e}")
        sys.stdout.flush()
    print(f"# load average at the end {[round(x, 2) for x in os.getloadavg()]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
