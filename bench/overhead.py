#!/usr/bin/env python
"""The HP/HR overhead: wall-clock of each base algorithm against its H-variant (issue 8, item 2).

    python bench/overhead.py                      # every pair below, 3 A/B pairs each
    python bench/overhead.py --cases dqn-CartPole --pairs 5
    python bench/overhead.py --profile            # also cProfile one H-run per case: where the time goes
    python bench/overhead.py --smoke              # tiny budgets: checks that the script starts
    python bench/overhead.py --paper --pairs 3 --scale 0.5   # the paper pairs only (issue 19's goal)
    python bench/overhead.py --paper --matched    # H-variant at beta0 = lambda = 1e-9: the same play
    python bench/overhead.py --matched --stub-hook --cases dqn-Pong   # also H with the prior's two calls stubbed
    python bench/overhead.py --prior reference    # the H-variant on the prior's numpy reference

Pairs: dqn/h-dqn, a2c/h-a2c, ppo/h-ppo on CartPole-v1 (no lookahead) and MiniGrid-DoorKey-5x5
(lookahead: the task's exact model predicts every action's reward, Phi and violation), sac/h-sac on
Pendulum-v1 (no lookahead; SAC has no discrete lookahead task); then the same pairs on paper tasks
with the paper's networks (Sec. IV-A, IV-D): dqn and ppo on Pong-RAM, a2c on Sokoban-10x10 and ppo
on MiniGrid-DoorKey-8x8 (both with lookahead, CNN), sac on BipedalWalker-v3, and the rest of the paper's
pairs (``--paper`` selects them all): dqn on the other four Atari-RAM tasks, ppo on Sokoban-10x10,
a2c on DoorKey-8x8, ppo on CoinRun and LunarLander, sac on LunarLanderContinuous.  Same seed and
budget; base and H-variant alternate A B B A (each goes first in every other pair); overhead = time(H) / time(base) - 1, median and range
over the pairs.  The goal (the paper's figure, Sec. IV-H; issue 19): <= 5 % on every paper pair.

Besides the end-to-end ratio, the "hook %" column is the CPU time spent inside the two calls of the
prior (``PriorHook.scores`` and ``observe``) during the H runs, over the base run's time: the
prior's own share, which the load of a shared machine moves far less than the ratio of two runs.
(The end-to-end ratio also carries what differs between the runs besides the prior: the H-variant
acts differently, so its episodes, resets and evaluations are not the base run's.)

Timed as in bench/throughput.py: CPU time of ``train`` in this process minus evaluation (the
wall-clock ratio is printed beside it; on a shared machine the CPU-time one is the steady figure) (evaluated only at
step 0 and at the end, one episode).  Both sides step the same probed envs (the predicate wrapper
runs for base runs too, since every run logs Phi): what differs is exactly the hooks -- HP's
sub-scores, the prior, the hashed memory's updates and the shaping term.  The wrapper's own cost
(and the lookahead's) is measured by bench/env_speed.py.

``--matched`` runs the H-variant with ``--beta0 1e-9 --lam 1e-9``: every line of HP and HR runs
(the hook is called whenever beta0 > 0, the shaping whenever lambda > 0), but the actions and
rewards are the base run's to within 1e-9, so both runs play the same episodes.  The end-to-end
ratio then is the compute cost of the method alone; without it, it also carries what the
H-variant's other play costs (an emulator's step costs more in some game states than in others,
and a run with more episodes resets more often).  The "same play" column says whether the two
runs ended with the same final evaluation score, which they do when they trained alike.  H-SAC
cannot be matched this way: its SIR draw picks one of K candidate actions even at beta ~ 0, so it
plays differently from SAC's single draw (its column says so).

``--stub-hook`` adds a third run to each pair: the H-variant with ``PriorHook.scores`` and
``observe`` replaced by stubs that return zeros of the right shapes at once (``StubbedHook``).  Its
ratio to the base ("outside hook %") is what the H-variant's lines outside the prior cost: the
shaping term, the replay's extra fields, the TD errors and Var Qbar it feeds back.  The rest of the
end-to-end overhead is the prior's, including what its calls cost the code around them (a call
that evicts the caches slows the next torch op too), which the "hook %" column cannot see.  With
zero scores the argmax and the draws are the base's, so use it with ``--matched`` for the same play.

``--prior`` picks the path the H-variant's prior runs: ``compiled`` (``--fast-prior``, what grids
run; the default) or ``reference`` (the numpy code of ``hp_hr``, what ``run.py`` runs by default).
Both give the same numbers, so the two tables differ only in the prior's cost.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")      # before numpy loads its BLAS: one thread
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
from throughput import chosen_cases, median_range, our_run_args, print_machine, run_ours  # noqa: E402

# name -> (base algorithm, task, budget, smoke budget, our extra flags)
CASES = {
    "dqn-CartPole": ("dqn", "CartPole-v1", 15_000, 300, ["--learning-starts", "2000"]),
    "dqn-DoorKey5": ("dqn", "MiniGrid-DoorKey-5x5", 6_000, 200, ["--learning-starts", "1000"]),
    "a2c-CartPole": ("a2c", "CartPole-v1", 40_000, 400, []),
    "a2c-DoorKey5": ("a2c", "MiniGrid-DoorKey-5x5", 8_000, 200, []),
    "ppo-CartPole": ("ppo", "CartPole-v1", 16 * 2048, 256, []),
    "ppo-DoorKey5": ("ppo", "MiniGrid-DoorKey-5x5", 4 * 2048, 256, []),
    "sac-Pendulum": ("sac", "Pendulum-v1", 7_000, 300, ["--learning-starts", "2000"]),
    # paper tasks (Sec. IV-A) with the paper's networks: where the ~5 % of the paper was measured
    "dqn-Pong": ("dqn", "Pong-RAM", 8_000, 200, ["--learning-starts", "2000"]),
    "ppo-Pong": ("ppo", "Pong-RAM", 4 * 2048, 256, []),
    "a2c-Sokoban": ("a2c", "Sokoban-10x10", 4_000, 200, []),
    "ppo-DoorKey8": ("ppo", "MiniGrid-DoorKey-8x8", 2 * 2048, 256, []),
    "sac-Bipedal": ("sac", "BipedalWalker-v3", 4_000, 300, ["--learning-starts", "1000"]),
    # the rest of the paper's pairs (Table 3)
    "dqn-Breakout": ("dqn", "Breakout-RAM", 8_000, 200, ["--learning-starts", "2000"]),
    "dqn-SpaceInvaders": ("dqn", "SpaceInvaders-RAM", 8_000, 200, ["--learning-starts", "2000"]),
    "dqn-MsPacman": ("dqn", "MsPacman-RAM", 8_000, 200, ["--learning-starts", "2000"]),
    "dqn-Montezuma": ("dqn", "Montezuma-RAM", 8_000, 200, ["--learning-starts", "2000"]),
    "ppo-Sokoban": ("ppo", "Sokoban-10x10", 2 * 2048, 256, []),
    "a2c-DoorKey8": ("a2c", "MiniGrid-DoorKey-8x8", 4_000, 200, []),
    "ppo-CoinRun": ("ppo", "CoinRun", 2 * 2048, 256, []),
    "ppo-LunarLander": ("ppo", "LunarLander-v2", 4 * 2048, 256, []),
    "sac-LunarLanderCont": ("sac", "LunarLanderContinuous-v2", 4_000, 300, ["--learning-starts", "1000"]),
}
PAPER_CASES = ("dqn-Pong", "dqn-Breakout", "dqn-SpaceInvaders", "dqn-MsPacman", "dqn-Montezuma", "ppo-Pong",
               "a2c-Sokoban", "ppo-Sokoban", "a2c-DoorKey8", "ppo-DoorKey8", "ppo-CoinRun", "ppo-LunarLander",
               "sac-LunarLanderCont", "sac-Bipedal")
SMOKE_CASES = ("dqn-CartPole", "a2c-CartPole", "ppo-CartPole", "sac-Pendulum")   # --smoke: the cheap ones
SMOKE_EXTRA = {"dqn": ["--learning-starts", "100"], "sac": ["--learning-starts", "100"],
               "ppo": ["--num-envs", "4", "--steps-per-update", "128"]}


class HookClock:
    """CPU seconds spent inside ``PriorHook.scores`` and ``PriorHook.observe`` (installed once)."""

    seconds = 0.0
    _installed = False

    @classmethod
    def install(cls) -> None:
        if cls._installed:
            return
        from hp_hr.hooks import PriorHook
        for name in ("scores", "observe"):
            original = getattr(PriorHook, name)

            def timed(self, *a, _original=original, **kw):
                c0 = time.process_time()
                try:
                    return _original(self, *a, **kw)
                finally:
                    cls.seconds += time.process_time() - c0
            setattr(PriorHook, name, timed)
        cls._installed = True


class StubbedHook:
    """While active, ``PriorHook.scores`` returns zeros (HP ``[B, A]`` and h_hat ``[B, A, 4]``, as
    numpy arrays or tensors, as asked) and ``observe`` does nothing: the H-variant without its prior."""

    def __init__(self):
        from hp_hr.hooks import PriorHook
        self.cls, self.zeros = PriorHook, {}

    def _scores(self, hook, obs, advantage, info=None, phi_s=None, candidates=None, update=True, numpy=False,
                centre=False):
        n_act = hook.n_actions if candidates is None else candidates.shape[1]
        key = (len(obs), n_act, numpy)
        if key not in self.zeros:
            hp, h_hat = np.zeros(key[:2]), np.zeros(key[:2] + (4,))
            if not numpy:
                import torch
                hp, h_hat = torch.zeros(key[:2]).to(hook.device), torch.zeros(key[:2] + (4,)).to(hook.device)
            self.zeros[key] = (hp, h_hat)
        return self.zeros[key]

    def __enter__(self):
        self.saved = self.cls.scores, self.cls.observe
        stub = self
        self.cls.scores = lambda hook, *a, **kw: stub._scores(hook, *a, **kw)
        self.cls.observe = lambda hook, *a, **kw: None
        return self

    def __exit__(self, *exc):
        self.cls.scores, self.cls.observe = self.saved


def profile_h_run(algo: str, env: str, steps: int, extra: list[str], out: str, top: int = 18) -> str:
    """cProfile one H-variant run; the functions of hp_hr/ and algorithms/ by own time."""
    module, args, task = our_run_args(algo, env, 0, steps, extra, out)
    prof = cProfile.Profile()
    prof.enable()
    module.train(args, task)
    prof.disable()
    stats = pstats.Stats(prof)
    total = stats.total_tt
    rows = []
    for (file, line, fn), (cc, nc, tt, ct, callers) in stats.stats.items():
        rows.append((tt, ct, nc, f"{os.path.relpath(file) if file.startswith('/') else file}:{line}({fn})"))
    hooks = sum(ct for tt, ct, nc, name in rows
                if name.startswith("hp_hr/hooks.py") and ("(scores)" in name or "(observe)" in name))
    buf = io.StringIO()
    buf.write(f"  profile of {algo} on {env}, {steps} steps: total {total:.2f} s; PriorHook.scores+observe "
              f"cumulative {hooks:.2f} s ({100 * hooks / total:.1f} %)\n")
    buf.write(f"  {'own s':>7} {'cum s':>7} {'calls':>8}  function\n")
    for tt, ct, nc, name in sorted(rows, reverse=True)[:top]:
        buf.write(f"  {tt:>7.2f} {ct:>7.2f} {nc:>8}  {name}\n")
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    p.add_argument("--paper", action="store_true", help="the paper's pairs only (overrides --cases)")
    p.add_argument("--pairs", type=int, default=3, help="A/B pairs per case")
    p.add_argument("--scale", type=float, default=1.0, help="multiply every budget")
    p.add_argument("--profile", action="store_true", help="cProfile one H-run per case and print the hot spots")
    p.add_argument("--json", default="", help="also write the figures to this JSON file")
    p.add_argument("--smoke", action="store_true", help="tiny budgets, one pair: checks the script starts")
    p.add_argument("--matched", action="store_true",
                   help="H-variant at beta0 = lambda = 1e-9: all of HP/HR's code runs, the play stays the base's")
    p.add_argument("--stub-hook", action="store_true",
                   help="also time the H-variant with the prior's two calls stubbed: what its other lines cost")
    p.add_argument("--prior", default="compiled", choices=("compiled", "reference"),
                   help="the H-variant's prior: the compiled path (--fast-prior, as grids run it) or the numpy reference")
    a = p.parse_args(argv)
    names = list(PAPER_CASES) if a.paper else chosen_cases(p, a.cases, CASES)
    if a.smoke:
        a.pairs, names = 1, [c for c in names if c in SMOKE_CASES]
    m = print_machine("HP/HR overhead: base vs H-variant, training CPU time (pairs A B, B A, ...); prior: "
                      + ("compiled (numba)" if a.prior == "compiled" else "numpy reference"))
    print("# seconds of CPU time of the process (time.process_time, robust to other jobs); wall-clock beside it")
    print(f"{'case':<19} {'lookahead':>9} {'steps':>7} {'base s':>7} {'H s':>7} {'overhead % CPU median [range]':>30}"
          f" {'overhead % wall median [range]':>31} {'hook % median [range]':>22}"
          + (f" {'same play':>9}" if a.matched else "")
          + (f" {'outside hook % median [range]':>30}" if a.stub_hook else ""))
    h_extra = ["--beta0", "1e-9", "--lam", "1e-9"] if a.matched else []
    path = [] if a.prior == "compiled" else ["--no-fast-prior"]           # after throughput's --fast-prior
    h_extra += path
    HookClock.install()
    results = {"machine": m, "prior": a.prior, "cases": {}}
    with tempfile.TemporaryDirectory(prefix="hphr-overhead-") as out:
        for name in names:
            algo, env, steps, smoke_steps, extra = CASES[name]
            if a.smoke:
                steps, extra = smoke_steps, SMOKE_EXTRA.get(algo, [])
            else:
                steps = max(int(steps * a.scale), 2048 if algo == "ppo" else 1)   # PPO: at least one update
            base_t, h_t, base_w, h_w, hook_t, same, stub_t = [], [], [], [], [], [], []
            sides = ("base", "h", "stub") if a.stub_hook else ("base", "h")
            if not a.smoke:       # not timed: first-call set-up and lazy imports of both sides
                for algo_name in (algo, "h-" + algo):
                    run_ours(algo_name, env, 0, smoke_steps, SMOKE_EXTRA.get(algo, []), out)
            for pair in range(a.pairs):
                # A B, then B A: the second run of a pair was measured up to ~9 % faster at equal
                # work (bench/README.md), so each side goes first in every other pair
                for side in (sides if pair % 2 == 0 else sides[::-1]):
                    if side == "base":
                        b = run_ours(algo, env, 0, steps, extra, out)
                    elif side == "stub":
                        with StubbedHook():
                            stub_t.append(run_ours("h-" + algo, env, 0, steps, extra + h_extra, out)["cpu_seconds"])
                    else:
                        HookClock.seconds = 0.0
                        h = run_ours("h-" + algo, env, 0, steps, extra + h_extra, out)
                        hook_t.append(HookClock.seconds)
                same.append(b["summary"].get("final_score") == h["summary"].get("final_score"))
                base_t.append(b["cpu_seconds"]); h_t.append(h["cpu_seconds"])
                base_w.append(b["seconds"]); h_w.append(h["seconds"])
            over = 100 * (np.array(h_t) / np.array(base_t) - 1)
            over_w = 100 * (np.array(h_w) / np.array(base_w) - 1)
            hook = 100 * np.array(hook_t) / np.array(base_t)
            from predicates.registry import get_task
            la = "yes" if get_task(env).has_lookahead else "no"
            print(f"{name:<19} {la:>9} {steps:>7,} {np.median(base_t):>7.2f} {np.median(h_t):>7.2f} "
                  f"{median_range(over):>30} {median_range(over_w):>31} {median_range(hook):>22}"
                  + (f" {sum(same):>4} of {len(same)}" if a.matched else "")
                  + (f" {median_range(100 * (np.array(stub_t) / np.array(base_t) - 1)):>30}" if a.stub_hook else ""))
            sys.stdout.flush()
            results["cases"][name] = {"steps": steps, "lookahead": la, "base_cpu_s": base_t, "h_cpu_s": h_t,
                                      "base_wall_s": base_w, "h_wall_s": h_w, "overhead_cpu_pct": over.tolist(),
                                      "overhead_wall_pct": over_w.tolist(), "hook_cpu_s": hook_t,
                                      "hook_pct": hook.tolist(), "matched": a.matched, "same_play": same,
                                      "stub_cpu_s": stub_t}
            if a.profile:
                print(profile_h_run("h-" + algo, env, steps, extra + path, out))
    paper = [n for n in names if n in PAPER_CASES]
    if paper and not a.smoke:
        worst = max(paper, key=lambda n: np.median(results["cases"][n]["overhead_cpu_pct"]))
        print(f"# paper pairs: the largest median overhead is {worst}'s, "
              f"{np.median(results['cases'][worst]['overhead_cpu_pct']):.1f} % (goal <= 5 %)")
    print(f"# load average at the end {[round(x, 2) for x in os.getloadavg()]}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
