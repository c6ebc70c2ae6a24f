"""The benchmark scripts start and print their tables (issue 8): each runs with ``--smoke``.

The benchmarks themselves are not part of the suite (they take minutes and measure the machine);
these checks only catch a script that no longer runs, e.g. after an algorithm's ``Args`` changed
and the SB3 mapping in bench/throughput.py no longer matches.  Tiny budgets: < 40 s together.
"""
import importlib.util
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HAS_SB3 = importlib.util.find_spec("stable_baselines3") is not None


def run_script(name: str, *extra: str) -> str:
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "bench", name), "--smoke", *extra], cwd=ROOT,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def table_rows(out: str) -> list[list[str]]:
    """The printed table's data rows (not the '#' header lines nor the column titles)."""
    lines = [ln for ln in out.splitlines() if ln.strip() and not ln.startswith("#")]
    return [ln.split() for ln in lines[1:]]


@pytest.mark.skipif(not HAS_SB3, reason="stable-baselines3 is a benchmark-only dependency (requirements-bench.txt)")
def test_throughput_smoke_prints_a_ratio_per_case():
    rows = table_rows(run_script("throughput.py"))
    assert [r[0] for r in rows] == ["ppo-CartPole", "dqn-CartPole", "sac-Pendulum"]
    for r in rows:
        ours, sb3, ratio = (float(x.replace(",", "")) for x in (r[2], r[3], r[4]))
        assert ours > 0 and sb3 > 0 and ratio == pytest.approx(ours / sb3, rel=0.02)


def test_overhead_smoke_prints_every_pair_without_lookahead(tmp_path):
    """On the prior's numpy reference (--prior reference); the stub-hook smoke below runs the compiled path."""
    rows = table_rows(run_script("overhead.py", "--prior", "reference", "--json", str(tmp_path / "o.json")))
    assert [r[0] for r in rows] == ["dqn-CartPole", "a2c-CartPole", "ppo-CartPole", "sac-Pendulum"]
    assert all(r[1] == "no" and float(r[3]) > 0 and float(r[4]) > 0 for r in rows)
    assert json.loads((tmp_path / "o.json").read_text())["prior"] == "reference"


def test_overhead_stub_hook_adds_the_outside_hook_column():
    rows = table_rows(run_script("overhead.py", "--matched", "--stub-hook"))
    assert [r[0] for r in rows] == ["dqn-CartPole", "a2c-CartPole", "ppo-CartPole", "sac-Pendulum"]
    # ... "same play" (n of n), then the outside-hook median [range]: one pair, so min = median = max
    for r in rows:
        med, lo, hi = float(r[-3]), float(r[-2].strip("[,")), float(r[-1].strip("]"))
        assert med == lo == hi and r[-5] == "of"


def test_stubbed_hook_returns_zeros_and_restores_the_prior():
    sys.path.insert(0, os.path.join(ROOT, "bench"))
    from types import SimpleNamespace

    import numpy as np
    import torch
    from gymnasium import spaces
    from overhead import StubbedHook

    from hp_hr.hooks import PriorHook
    hook = PriorHook(SimpleNamespace(weights_v=(0.25,) * 4, eta=1.0, kappa=0.5, seed=0),
                     spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(3), memory_size=2 ** 10)
    obs = np.linspace(-1, 1, 8, dtype=np.float32).reshape(2, 4)
    feed = (obs, np.array([0, 2]), np.array([0.5, -1.0]), np.ones(2), np.zeros(2), np.ones(2), np.zeros(2))
    original = PriorHook.scores, PriorHook.observe
    with StubbedHook():
        hp, h_hat = hook.scores(obs, None, numpy=True)
        assert hp.shape == (2, 3) and h_hat.shape == (2, 3, 4) and not hp.any() and not h_hat.any()
        hp_t, _ = hook.scores(obs, None)
        assert isinstance(hp_t, torch.Tensor) and hp_t.shape == (2, 3)
        hook.observe(*feed)
        assert not hook.memory.table.any()                   # nothing reached the memory
    assert (PriorHook.scores, PriorHook.observe) == original
    hook.observe(*feed)
    assert hook.memory.table.any()                           # the real observe again


@pytest.mark.skipif(not HAS_SB3, reason="stable-baselines3 is a benchmark-only dependency (requirements-bench.txt)")
def test_parity_smoke_evaluates_both_sides():
    rows = table_rows(run_script("parity.py"))
    assert [r[0] for r in rows] == ["ppo-CartPole", "dqn-CartPole", "a2c-CartPole", "sac-Pendulum"]
    for r in rows:
        assert "spread" in " ".join(r)


def test_floor_smoke_prints_the_parts_and_ours_over_their_sum():
    rows = table_rows(run_script("floor.py"))
    assert [r[0] for r in rows] == ["ppo-CartPole", "dqn-CartPole"]
    for r in rows:
        env, fwd, upd, floor, ours = (float(x) for x in r[2:7])
        assert min(env, fwd, upd) > 0 and floor == pytest.approx(env + fwd + upd, abs=0.2)
        assert float(r[7]) == pytest.approx(ours / floor, rel=0.05)   # one round: the median is the ratio


def test_memory_smoke_reports_a_peak_rss():
    rows = table_rows(run_script("memory.py"))
    assert rows and rows[0][0] == "dqn-Pong-RAM-full"
    assert float(rows[0][3].replace(",", "")) > 50          # MiB: python + torch alone exceed this


def test_calls_smoke_times_the_hooks_calls_inside_both_runs():
    out = run_script("calls.py")
    blocks = out.split("\n\n")[1:]
    assert [b.split(":")[0].strip() for b in blocks] == ["dqn-CartPole", "a2c-CartPole"]
    for block, steps in zip(blocks, (300, 400)):
        rows = {ln[:32].strip(): ln[32:].split() for ln in block.splitlines()[2:]}
        calls, base, h_call, h_step = rows["PriorHook.scores"]
        # scores runs once per vector step in the H run only; its cost per step is calls x cost per call
        assert base == "-" and float(h_call) > 0 and float(calls) > 0
        assert float(h_step) == pytest.approx(float(calls) * float(h_call), rel=0.02, abs=0.02)
        assert float(rows["PriorHook.observe"][0]) > 0
        whole = rows["the whole run, CPU us/step"]
        assert float(whole[0]) > 0 and float(whole[1]) > 0
