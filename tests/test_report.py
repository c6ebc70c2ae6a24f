"""The report on a synthetic runs folder: every table with the paper's columns, non-empty figures,
clear messages for bad input."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import report, tables
from protocol.studies import STRENGTH_GRID
from runkeeper.cli import UsageError

from test_endpoints import write_run

SEEDS = (0, 7, 13, 21, 42)
STEPS = np.arange(0, 101, 5) * 1000          # 21 evaluations, budget 100k


def curve(lo, hi, speed, seed, noise=0.05):
    rng = np.random.default_rng(seed)
    t = STEPS / STEPS[-1]
    return lo + (hi - lo) * (1 - np.exp(-speed * t)) + noise * (hi - lo) * rng.standard_normal(len(t))


def make_runs(root: Path):
    # Pong-like (negative start) on Atari, two pairs and the secondary baselines; the H-variants learn faster
    for s in SEEDS:
        for algo, speed in (("dqn", 3), ("h-dqn", 6), ("ppo", 3), ("h-ppo", 5), ("pbrs-ppo", 4), ("rnd-ppo", 3)):
            write_run(root, "Pong-RAM", algo, s, STEPS, curve(-21, 18, speed, s * 31 + speed), domain="atari",
                      wall_s=(10.0 + 0.1 * s) * (1.05 if algo.startswith("h-") else 1.0))
        write_run(root, "CartPole-v1", "ppo", s, STEPS, curve(10, 400, 2, s), domain="classic")
        write_run(root, "CartPole-v1", "h-ppo", s, STEPS, curve(10, 450, 4, s + 100), domain="classic")
        for b in STRENGTH_GRID:                   # the report reads the grid's own tags
            write_run(root, "CartPole-v1", "h-ppo", s, STEPS, curve(10, 400 + 50 * b, 2 + 2 * b, s + 7), tag=f"beta{b:g}",
                      domain="classic")
            write_run(root, "CartPole-v1", "h-ppo", s, STEPS, curve(10, 420, 3 + b, s + 9), tag=f"lam{b:g}",
                      domain="classic")
        write_run(root, "CartPole-v1", "h-ppo", s, STEPS, curve(10, 430, 3, s + 5), tag="corrupt25", domain="classic")
    # audit logs (runkeeper/audit.py format) for the H-DQN runs: Fig. 1a and 1b
    for s in SEEDS:
        rng = np.random.default_rng(s)
        folder = root / "Pong-RAM" / "h-dqn" / f"seed{s}"
        lines = [{"kind": "header", "components": ["sama", "dana", "bheda", "danda"], "action_names": ["NOOP", "UP", "DOWN"],
                  "predicates": ["tracking", "paddle_centre"], "alpha": [0.5, 0.5], "gamma": 0.99, "lam": 0.5}]
        for step in range(0, 100_000, 2_000):
            c = rng.normal(0, 0.1, 4)
            lines.append({"kind": "decision", "step": step, "state": "ab", "action": int(rng.integers(3)), "beta": 0.6,
                          "p_base": 0.3, "p_prior": 0.35, "log_odds": float(c.sum() - 0.01), "log_z": 0.01,
                          "components": dict(zip(["sama", "dana", "bheda", "danda"], c.tolist()))})
            lines.append({"kind": "reward", "step": step, "reward": 0.0, "shaped": 0.02, "terminated": False,
                          "increments": {"tracking": 0.02 + 0.001 * rng.normal(), "paddle_centre": 0.001 * rng.normal()}})
        (folder / "audit.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n{\"kind\": \"dec")
    # a crashed run (no summary.json) that the report must leave out and name
    write_run(root, "CartPole-v1", "ppo", 99, STEPS[:3], [1, 2, 3], domain="classic", finished=False)


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    make_runs(root)
    return root, report.build(root, root / "report", n_boot=1000)


def test_tables_have_the_papers_columns(built):
    root, res = built
    out = Path(res["out"])
    t3a = read_csv(out / "table3a.csv")
    assert list(t3a[0]) == tables.TABLE3_HEAD
    assert {r["Pair"] for r in t3a} == {"DQN→H-DQN", "PPO→H-PPO"}
    t3e = read_csv(out / "table3e.csv")                     # CartPole is not a paper task
    assert [r["Task"] for r in t3e] == ["CartPole-v1"]
    t2 = read_csv(out / "table2_aggregate.csv")
    assert [r["Metric"] for r in t2][0].startswith("Steps to 80%")
    assert {"Value", "CI low (95%)", "CI high (95%)", "Unit"} <= set(t2[0])
    for name in ("per_run", "comparisons", "table3_domains", "table_pbrs_ppo", "table_rnd_ppo", "table_ablation",
                 "table_robustness", "robust_aggregates", "overhead"):
        assert (out / f"{name}.csv").stat().st_size > 0
    for name in ("table2_aggregate", "table3a", "overhead", "report"):
        assert (out / f"{name}.md").read_text().count("|") > 10
    comp = read_csv(out / "comparisons.csv")
    assert list(comp[0]) == tables.DETAIL_COLS
    # Pong-RAM has two pairs: DQN is its primary pair (Sec. VI), PPO goes to the family of the other pairs
    assert {c["family"] for c in comp} == {"primary", "other pairs", "pbrs-ppo", "rnd-ppo", "ablation", "stress"}


def test_numbers_make_sense(built):
    _, res = built
    prim = [c for c in res["comparisons"] if c["kind"] == "pair"]
    assert len(prim) == 3
    # one primary pair per task (Sec. VI: DQN on Atari); Holm over 2 tasks x 3 endpoints
    assert sorted((c["task"], c["base"]) for c in prim if c["primary"]) == [("CartPole-v1", "ppo"), ("Pong-RAM", "dqn")]
    assert res["families"]["primary"]["m"] == 6 and res["families"]["other pairs"]["m"] == 3
    for c in prim:
        # the H-variants were generated to learn twice as fast: fewer steps, a positive reduction
        assert c["d_steps_pct"] > 20 and c["d_steps_lo"] <= c["d_steps_pct"] <= c["d_steps_hi"]
        assert c["g_steps"] < 0                             # g is H minus base: fewer steps
        assert 0 <= c["holm_p_steps"] <= 1 and c["holm_p_steps"] >= c["p_welch_steps"]
        assert c["n_paired"] == 5
    # Holm within the primary family: adjusted >= raw, monotone in raw order
    ps = sorted((c[k], c[a]) for c in prim if c["primary"]
                for k, a in (("p_welch_steps", "holm_p_steps"), ("p_welch_final", "holm_p_final")))
    assert all(a1 <= a2 + 1e-12 for (_, a1), (_, a2) in zip(ps, ps[1:]))
    per_run = read_csv(Path(res["out"]) / "per_run.csv")
    assert len(per_run) == 5 * 6 + 5 * 2 + 5 * 9
    assert any("seed99" in line and "summary.json" in line for line in res["left_out"])


def test_overhead_and_robustness(built):
    _, res = built
    ov = {(r["Task"], r["Method"]): r for r in read_csv(Path(res["out"]) / "overhead.csv")}
    assert float(ov[("Pong-RAM", "h-dqn")]["Overhead vs base %"]) == pytest.approx(5.0, abs=0.2)
    assert ov[("Pong-RAM", "dqn")]["Overhead vs base %"] == ""   # a base has no overhead against itself
    rob = read_csv(Path(res["out"]) / "table_robustness.csv")
    assert rob[0]["Clean"] == "h-ppo" and rob[0]["Corrupt"] == "h-ppo+corrupt25"
    assert "no GPU" in (Path(res["out"]) / "overhead.md").read_text()


def test_figures_are_non_empty_pngs(built):
    _, res = built
    out = Path(res["out"])
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert "fig4_steps_reduction.png" in pngs
    assert "fig2_curves_Pong-RAM.png" in pngs and "fig2_curves_CartPole-v1.png" in pngs
    assert "fig3_ablation_CartPole-v1_h-ppo.png" in pngs
    assert "fig1a_logodds_Pong-RAM_h-dqn.png" in pngs and "fig1b_phi_Pong-RAM_h-dqn.png" in pngs
    for p in out.glob("*.png"):
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not list(out.glob(".*.tmp"))                     # atomic writes leave no temporary files


def test_bad_input(tmp_path):
    with pytest.raises(UsageError, match="no such folder"):
        report.build(tmp_path / "nope")
    write_run(tmp_path, "T", "ppo", 0, STEPS[:3], [1, 2, 3], finished=False)
    with pytest.raises(UsageError, match="no finished run"):
        report.build(tmp_path)


def test_mismatched_seeds_and_missing_baseline_are_reported(tmp_path):
    for s in (0, 7, 13):
        write_run(tmp_path, "T", "ppo", s, STEPS, curve(0, 1, 2, s))
    for s in (7, 13, 21):
        write_run(tmp_path, "T", "h-ppo", s, STEPS, curve(0, 1, 4, s))
    for s in (0, 7):
        write_run(tmp_path, "T", "h-dqn", s, STEPS, curve(0, 1, 4, s))   # no dqn runs at all
    res = report.build(tmp_path, n_boot=200, figures=False)
    (c,) = [c for c in res["comparisons"] if c["family"] == "primary"]
    assert c["n_paired"] == 2 and "seeds differ" in c["notes"]
    assert any("h-dqn" in line and "baseline dqn" in line for line in res["left_out"])
    assert "seeds differ" in (Path(res["out"]) / "comparisons.csv").read_text()


def test_report_through_run_py(tmp_path):
    for s in (0, 7):
        write_run(tmp_path, "T", "ppo", s, STEPS, curve(0, 1, 2, s))
        write_run(tmp_path, "T", "h-ppo", s, STEPS, curve(0, 1, 4, s))
    res = subprocess.run([sys.executable, "run.py", "--report", str(tmp_path), "--report-out", str(tmp_path / "r")],
                         cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "r" / "table3e.md").exists() and (tmp_path / "r" / "report.md").exists()
    bad = subprocess.run([sys.executable, "run.py", "--report", str(tmp_path / "missing")],
                         cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no such folder" in bad.stderr and "Traceback" not in bad.stderr


def test_a_measured_pair_is_put_beside_the_paper_figure_for_the_same_pair_or_its_larger_task():
    from protocol.paper_numbers import AGGREGATE, DOMAINS, paper_figure
    what, deltas, p = paper_figure("LunarLander-v2", "PPO→H-PPO", "box2d")
    assert deltas == (35.5, -0.5, 70.5) and p == (0.0, 0.9, 1.0) and what == "LunarLander-v2 PPO→H-PPO"
    what, deltas, _ = paper_figure("Sokoban-7x7", "A2C→H-A2C", "grid")
    assert deltas == (35.7, 2.1, 66.5) and "Sokoban-10x10" in what and "larger task" in what
    assert paper_figure("Pendulum-v1", "SAC→H-SAC", "classic")[1] == tuple(v[0] for v in AGGREGATE.values())
    assert paper_figure("Acrobot-v1", "PPO→H-PPO", "box2d")[1] == DOMAINS["box2d"]


def test_the_report_refuses_to_write_into_a_run_folder(tmp_path):
    """--report-out inside a run's folder (finished, or one whose config.json and evals.csv say it runs)."""
    for algo in ("ppo", "h-ppo"):
        write_run(tmp_path, "CartPole-v1", algo, 0, STEPS, curve(10, 400, 2, 0))
    run = tmp_path / "CartPole-v1" / "ppo" / "seed0"
    before = sorted(p.name for p in run.iterdir())
    for target in (run, run / "report"):
        with pytest.raises(UsageError, match="--report-out"):
            report.build(tmp_path, target, n_boot=200, figures=False)
    (run / "summary.json").unlink()                      # a run that has not ended yet
    with pytest.raises(UsageError, match="--report-out"):
        report.build(tmp_path, run / "report", n_boot=200, figures=False)
    assert sorted(p.name for p in run.iterdir()) == [n for n in before if n != "summary.json"]
