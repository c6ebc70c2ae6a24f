"""The report on imperfect run folders (issue 17): each case on a synthetic runs folder.

Non-finite evaluations, failed and short runs are left out and named; the n printed is the n used;
warnings for few seeds, a missing partner and a baseline too close to zero; Holm families with one
primary pair per task and m in each caption; aggregate CIs that carry seed uncertainty; figures
that print n/a, not "nan%"; determinism; pairs and ablations found from the folders present.
"""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import endpoints as ep
from protocol import figures, report
from protocol.aggregates import CURVE_POINTS
from protocol.comparisons import wilcoxon_floor_note
from runkeeper.cli import UsageError
from runkeeper.seeding import PAPER_SEEDS

from test_endpoints import write_run

REPO = Path(__file__).resolve().parents[1]
SEEDS10 = PAPER_SEEDS
STEPS = np.arange(0, 101, 5) * 1000          # 21 evaluations, budget 100k
NB = 200                                       # bootstrap resamples: enough to test, fast


def curve(lo, hi, speed, seed, noise=0.05, steps=STEPS):
    rng = np.random.default_rng(seed)
    t = np.asarray(steps) / STEPS[-1]
    return lo + (hi - lo) * (1 - np.exp(-speed * t)) + noise * (hi - lo) * rng.standard_normal(len(t))


def pair(root, task, base, seeds=SEEDS10, domain="classic", lo=0.0, hi=100.0, speed_b=2.0, speed_h=4.0, offset=0):
    for s in seeds:
        write_run(root, task, base, s, STEPS, curve(lo, hi, speed_b, s + offset), domain=domain)
        write_run(root, task, f"h-{base}", s, STEPS, curve(lo, hi * 1.05, speed_h, s + 1000 + offset), domain=domain)


def read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def rewrite_evals(folder: Path, row: int, value: str):
    """Set evals.csv's return_mean of data row ``row`` (0-based, negative from the end) to ``value``."""
    lines = (folder / "evals.csv").read_text().splitlines()
    idx = 1 + (row if row >= 0 else len(lines) - 1 + row)
    cells = lines[idx].split(",")
    cells[1] = value
    lines[idx] = ",".join(cells)
    (folder / "evals.csv").write_text("\n".join(lines) + "\n")


def the_pair(res, task="T", base="ppo"):
    (c,) = [c for c in res["comparisons"] if c["task"] == task and c["base"] == base and c["kind"] == "pair"]
    return c


# --------------------------------------------------------------------------------------------
# Non-finite evaluations
# --------------------------------------------------------------------------------------------

def test_nan_in_a_baseline_seed_near_the_end_leaves_that_row_out(tmp_path):
    pair(tmp_path, "T", "ppo")
    rewrite_evals(tmp_path / "T" / "ppo" / "seed7", -2, "nan")      # inside the plateau window
    res = report.build(tmp_path, n_boot=NB, figures=False)
    assert any("T/ppo/seed7" in line and "not a finite number" in line for line in res["left_out"])
    per_run = read_csv(Path(res["out"]) / "per_run.csv")
    thr = {float(r["threshold"]) for r in per_run}
    assert len(thr) == 1 and np.isfinite(thr.pop())                 # a NaN row would make it NaN
    h = [r for r in per_run if r["method"] == "h-ppo"]
    assert all(r["crossed"] == "True" for r in h) and len(h) == 10   # not "never crossed" everywhere
    c = the_pair(res)
    assert c["n_base"] == 10 and c["n_base_final"] == 10 and np.isfinite(c["base_final_mean"])
    assert 0 < c["d_steps_pct"] < 100 and c["holm_p_steps"] < 0.05


def test_nan_just_before_a_crossing_interpolates_over_the_gap(tmp_path):
    pair(tmp_path, "T", "ppo")
    runs, _ = ep.discover(tmp_path)
    thr = ep.baseline_threshold([r for r in runs if r.method == "ppo"])
    h7 = next(r for r in runs if r.method == "h-ppo" and r.seed == 7)
    i = int(np.nonzero(h7.returns >= thr.value)[0][0])
    assert i >= 2
    rewrite_evals(h7.path, i - 1, "nan")
    keep = np.arange(len(h7.steps)) != i - 1
    expect = ep.steps_to_threshold(h7.steps[keep], h7.returns[keep], thr.value, h7.budget)
    res = report.build(tmp_path, n_boot=NB, figures=False)
    row = next(r for r in read_csv(Path(res["out"]) / "per_run.csv") if r["method"] == "h-ppo" and r["seed"] == "7")
    assert row["crossed"] == "True" and float(row["steps_to_80"]) == pytest.approx(expect[0])
    c = the_pair(res)
    assert c["n_h"] == c["n_h_steps"] == 10 and np.isfinite(c["h_steps_median"])
    md = (Path(res["out"]) / "table3e.md").read_text()
    assert "n/a" not in md.split("\n")[-2]                            # the pair's row has every number


# --------------------------------------------------------------------------------------------
# Failed and short runs
# --------------------------------------------------------------------------------------------

def test_failed_run_is_left_out_with_its_reason(tmp_path):
    pair(tmp_path, "T", "ppo")
    # seed 7 of the baseline diverged late: it would move the baseline's stability a lot
    d = write_run(tmp_path, "T", "ppo", 7, STEPS, curve(0, 100, 2, 7) * np.r_[np.ones(16), np.full(5, 0.05)])
    summ = json.loads((d / "summary.json").read_text())
    summ.update(status="failed", reason="non-finite loss at step 80000")
    (d / "summary.json").write_text(json.dumps(summ))
    res = report.build(tmp_path, n_boot=NB, figures=False)
    assert any("T/ppo/seed7" in line and "'failed'" in line and "non-finite loss" in line for line in res["left_out"])
    c = the_pair(res)
    assert c["n_base"] == 9 and c["n_paired"] == 9
    finals = [ep.final_score(curve(0, 100, 2, s)) for s in SEEDS10 if s != 7]
    assert c["base_stab"] == pytest.approx(ep.stability(finals))
    assert "- " + next(line for line in res["left_out"] if "seed7" in line) in (Path(res["out"]) / "report.md").read_text()


def test_short_finished_run_is_left_out_and_early_stopped_one_flagged(tmp_path):
    pair(tmp_path, "T", "ppo")
    write_run(tmp_path, "T", "h-ppo", 7, STEPS[:13], curve(0, 105, 4, 1007)[:13])              # status finished
    write_run(tmp_path, "T", "h-ppo", 13, STEPS[:15], curve(0, 105, 4, 1013)[:15], early_stopped=True, budget=100_000)
    res = report.build(tmp_path, n_boot=NB, figures=False)
    assert any("T/h-ppo/seed7" in line and "end at step 60000" in line and "early_stopped" in line
               for line in res["left_out"])
    assert any("T/h-ppo/seed13" in line and "early-stopped" in line for line in res["notes"])
    c = the_pair(res)
    assert c["n_h"] == 9                                             # seed 7 out, seed 13 in
    assert "seed13" not in " ".join(res["left_out"])


# --------------------------------------------------------------------------------------------
# Warnings: few seeds, a missing partner, a baseline too close to zero
# --------------------------------------------------------------------------------------------

def test_few_seeds_and_missing_partners_are_warned(tmp_path):
    pair(tmp_path, "T", "ppo", seeds=(0, 7, 13))
    for s in (0, 7, 13, 21, 42):
        write_run(tmp_path, "T", "a2c", s, STEPS, curve(0, 100, 2, s))        # no h-a2c
        write_run(tmp_path, "T", "h-sac", s, STEPS, curve(0, 100, 2, s))      # no sac
    res = report.build(tmp_path, n_boot=NB, figures=False)
    assert any("T/ppo: 3 seed(s) used (< 5)" in n for n in res["notes"])
    assert any("T/h-ppo: 3 seed(s) used (< 5)" in n for n in res["notes"])
    assert any("a2c has no H-variant h-a2c" in n for n in res["notes"])
    assert any("h-sac" in line and "baseline sac" in line for line in res["left_out"])
    md = (Path(res["out"]) / "report.md").read_text()
    assert "### Warnings" in md and "3 seed(s) used" in md
    row = read_csv(Path(res["out"]) / "table3e.csv")[0]
    assert row["n base"] == "3" and row["n H"] == "3"


def test_baseline_near_zero_gives_absolute_not_relative_final_change(tmp_path):
    # a Pong-like task (-21..21) whose baseline ends at about 0.9: a relative change would read +2000%
    for s in SEEDS10:
        write_run(tmp_path, "T", "ppo", s, STEPS, curve(-21, 0.9, 3, s, noise=0.02), domain="atari")
        write_run(tmp_path, "T", "h-ppo", s, STEPS, curve(-21, 19.0, 3, s + 50, noise=0.02), domain="atari")
    res = report.build(tmp_path, n_boot=NB, figures=False)
    c = the_pair(res)
    assert c["small_scale"] and np.isnan(c["d_final_pct"]) and np.isnan(c["d_stab_pct"])
    assert c["d_final_abs"] == pytest.approx(c["h_final_mean"] - c["base_final_mean"]) and c["d_final_abs"] > 15
    assert any("ΔFinal abs" in n and "not meaningful" in n for n in res["notes"])
    row = read_csv(Path(res["out"]) / "table3a.csv")[0]
    assert row["ΔFinal %"] == "" and float(row["ΔFinal abs"]) > 15
    t2 = {r["Metric"]: r for r in read_csv(Path(res["out"]) / "table2_aggregate.csv")}
    assert t2["Final score improvement (median)"]["Pairs"] == "0"
    # the improvement itself still counts, from the raw means, when it is significant
    assert t2["Final score improvement (median)"]["Tasks significant (primary pair, adj p < 0.05)"] == "1/1"


# --------------------------------------------------------------------------------------------
# Holm families: one primary pair per task, m in every caption, significance per task
# --------------------------------------------------------------------------------------------

def make_three_tasks(root, seeds=SEEDS10[:7]):
    pair(root, "A", "dqn", seeds, domain="atari", offset=1)
    pair(root, "A", "ppo", seeds, domain="atari", offset=2)
    pair(root, "B", "ppo", seeds, domain="grid", offset=3)
    pair(root, "B", "a2c", seeds, domain="grid", offset=4)
    pair(root, "LunarLander-v2", "ppo", seeds, domain="box2d", offset=5)
    pair(root, "LunarLanderContinuous-v2", "sac", seeds, domain="box2d", offset=6)


def test_primary_family_is_one_pair_per_task(tmp_path):
    make_three_tasks(tmp_path)
    res = report.build(tmp_path, n_boot=NB, figures=False)
    pairs = [c for c in res["comparisons"] if c["kind"] == "pair"]
    assert len(pairs) == 6
    # Sec. VI: DQN on Atari, A2C on grid, SAC on continuous control; the two LunarLander ids are one task
    assert sorted((c["task"], c["base"]) for c in pairs if c["primary"]) == [
        ("A", "dqn"), ("B", "a2c"), ("LunarLanderContinuous-v2", "sac")]
    assert res["families"]["primary"]["m"] == 9 and res["families"]["other pairs"]["m"] == 9
    out = Path(res["out"])
    t2 = read_csv(out / "table2_aggregate.csv")
    assert t2[0]["Tasks significant (primary pair, adj p < 0.05)"] == "3/3"    # tasks, not 6 pairs
    assert t2[0]["Pairs"] == "6"
    assert "m = 9" in (out / "table2_aggregate.md").read_text().split("\n")[0]
    for name in ("table3a", "table3b", "table3c"):
        head = (out / f"{name}.md").read_text().split("\n")[0]
        assert "'primary', m = 9" in head and "'other pairs', m = 9" in head
    fams = {r["Task"] + r["Pair"]: r["Holm family (m)"] for r in read_csv(out / "table3a.csv")}
    assert fams == {"ADQN→H-DQN": "primary (9)", "APPO→H-PPO": "other pairs (9)"}
    # 7 paired seeds: the smallest exact Wilcoxon p is 2/128; times m = 9 it is 0.14 -- said where printed
    tests_md = (out / "table_tests.md").read_text()
    assert "no Holm-adjusted Wilcoxon p in the family 'primary' can fall below 0.05" in tests_md
    full = report.build(tmp_path, tmp_path / "full", n_boot=NB, figures=False, family="full")
    assert set(full["families"]) == {"all pairs"} and full["families"]["all pairs"]["m"] == 18
    assert "m = 18" in (tmp_path / "full" / "table2_aggregate.md").read_text().split("\n")[0]
    with pytest.raises(UsageError, match="--family"):
        report.build(tmp_path, n_boot=NB, figures=False, family="pairs")


def test_wilcoxon_floor_note_at_the_papers_numbers():
    # n = 10: the smallest exact two-sided p is 2/1024; Holm over the paper's m = 30 gives >= 0.0586
    note = wilcoxon_floor_note("primary", {"n_paired": 10, "m_wilcoxon": 30})
    assert "2/2^10" in note and "0.0586" in note and "can fall below 0.05" in note
    assert "cannot" not in wilcoxon_floor_note("x", {"n_paired": 10, "m_wilcoxon": 18})
    assert "can fall below" not in wilcoxon_floor_note("x", {"n_paired": 10, "m_wilcoxon": 18})


# --------------------------------------------------------------------------------------------
# Aggregate CIs carry the seed uncertainty (a bootstrap of runs within task and method)
# --------------------------------------------------------------------------------------------

def test_aggregate_intervals_resample_runs_not_pair_estimates(tmp_path):
    # three tasks with the very same runs: every per-pair estimate is the same number, so resampling
    # the per-pair estimates (as before) gives a point interval; the runs' spread must show instead
    for task in ("T1", "T2", "T3"):
        for s in SEEDS10:
            write_run(tmp_path, task, "ppo", s, STEPS, curve(0, 100, 2, s, noise=0.15))
            write_run(tmp_path, task, "h-ppo", s, STEPS, curve(0, 104, 2.6, s + 500, noise=0.15))
    res = report.build(tmp_path, n_boot=NB, figures=False)
    out = Path(res["out"])
    for r in read_csv(out / "table2_aggregate.csv"):
        lo, v, hi = float(r["CI low (95%)"]), float(r["Value"]), float(r["CI high (95%)"])
        assert lo < v < hi, r["Metric"]
    agg = {r["Statistic"]: r for r in read_csv(out / "robust_aggregates.csv")}
    poi = agg["P(H final > base final), mean over pairs"]
    assert float(poi["CI low (95%)"]) < float(poi["Value"]) < float(poi["CI high (95%)"])
    assert poi["Strata"] == "3" and poi["Runs"] == "60"
    curves = read_csv(out / "iqm_curves.csv")
    assert len(curves) == CURVE_POINTS and float(curves[-1]["h_lo"]) < float(curves[-1]["h"])
    prof = read_csv(out / "performance_profile.csv")
    assert float(prof[0]["base"]) == 1.0 and float(prof[-1]["h"]) == 0.0


# --------------------------------------------------------------------------------------------
# Figures: the readings in the labels, bands labelled, n/a drawn as n/a, missing figures named
# --------------------------------------------------------------------------------------------

def _texts(fig) -> list[str]:
    out = [t.get_text() for t in fig.findobj(lambda o: hasattr(o, "get_text"))]
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg:
            out += [t.get_text() for t in leg.get_texts()]
    return out


def test_figures_label_readings_and_draw_na_as_na(tmp_path, monkeypatch):
    pair(tmp_path, "Good", "ppo")
    for s in SEEDS10:                                   # the baseline never improves: Δsteps% is n/a
        write_run(tmp_path, "Flat", "ppo", s, STEPS, 5 - STEPS / 1e5 + 0.01 * np.random.default_rng(s).normal(size=21))
        write_run(tmp_path, "Flat", "h-ppo", s, STEPS, curve(5, 9, 3, s))
    figs = {}

    def keep(fig, path):
        figs[Path(path).name] = (_texts(fig), fig)
    monkeypatch.setattr(figures, "_save_fig", keep)
    monkeypatch.setattr("matplotlib.pyplot.close", lambda fig=None: None)
    res = report.build(tmp_path, n_boot=NB)
    assert np.isnan(the_pair(res, "Flat")["d_steps_pct"])
    every = [t for texts, _ in figs.values() for t in texts]
    assert not any("nan" in t.lower() for t in every)
    f2, _ = figs["fig2_curves_Flat.png"]
    assert any("Δsteps n/a" in t for t in f2)
    assert any(t.startswith(f"{figures.THRESHOLD_LABEL} = ") for t in f2)
    assert figures.BAND_LABEL in f2
    f4, fig4 = figs["fig4_steps_reduction.png"]
    assert any(t.strip() == "n/a" for t in f4)
    assert len(fig4.axes[0].patches) == 1                # one bar: Good's; none (not a zero bar) for Flat
    assert any("Fig. 3 not drawn" in n for n in res["notes"]) and any("Fig. 1 not drawn" in n for n in res["notes"])
    assert "Fig. 1 not drawn" in (Path(res["out"]) / "report.md").read_text()


# --------------------------------------------------------------------------------------------
# Bad input: one clear line
# --------------------------------------------------------------------------------------------

def test_bad_summary_and_bad_out_give_one_line(tmp_path):
    pair(tmp_path, "T", "ppo", seeds=(0, 7))
    (tmp_path / "T" / "ppo" / "seed7" / "summary.json").write_text("[]")
    (tmp_path / "T" / "h-ppo" / "seed7" / "summary.json").write_text("{not json")
    res = report.build(tmp_path, n_boot=NB, figures=False)
    assert any("seed7" in line and "holds a JSON list, expected an object" in line for line in res["left_out"])
    assert any("seed7" in line and "not valid JSON" in line for line in res["left_out"])
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    with pytest.raises(UsageError, match="--report-out: .* is a file"):
        report.build(tmp_path, a_file, n_boot=NB, figures=False)
    only = tmp_path / "only"
    write_run(only, "T", "ppo", 0, STEPS, curve(0, 1, 2, 0))
    (only / "T" / "ppo" / "seed0" / "summary.json").write_text("[]")
    with pytest.raises(UsageError, match="no finished run .* holds a JSON list"):
        report.build(only, n_boot=NB, figures=False)
    # through run.py (one process start: ~4 s on a busy machine): exit 2, one line, no traceback
    r = subprocess.run([sys.executable, "run.py", "--report", str(only)], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "--report: no finished run" in r.stderr


# --------------------------------------------------------------------------------------------
# Determinism: the same folders give byte-identical tables, in another process too
# --------------------------------------------------------------------------------------------

def test_report_is_byte_identical_when_run_twice(tmp_path):
    runs = tmp_path / "runs"
    make_three_tasks(runs, seeds=(0, 7, 13, 21, 42))
    for s in (0, 7, 13, 21, 42):
        write_run(runs, "B", "h-ppo", s, STEPS, curve(0, 104, 3, s + 77), tag="hp-only", domain="grid")
    report.build(runs, tmp_path / "r1", n_boot=NB, figures=False)
    code = ("import sys; sys.path.insert(0, '.'); from protocol import report; "
            f"report.build({str(runs)!r}, {str(tmp_path / 'r2')!r}, n_boot={NB}, figures=False)")
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "r1").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "r2").iterdir()) and len(names) > 20
    for name in names:
        assert (tmp_path / "r1" / name).read_bytes() == (tmp_path / "r2" / name).read_bytes(), name


# --------------------------------------------------------------------------------------------
# Pairs and ablations from the folders present (--protocol small's layout, custom grids)
# --------------------------------------------------------------------------------------------

def test_pairs_and_ablation_matrix_from_the_folders(tmp_path):
    seeds = (0, 7, 13, 21, 42)
    # DoorKey-like: ppo and a2c pairs, pbrs-ppo (HR only for PPO) and h-ppo+hp-only
    pair(tmp_path, "D", "ppo", seeds, domain="grid", offset=1)
    pair(tmp_path, "D", "a2c", seeds, domain="grid", offset=2)
    # a custom task with a dqn pair, its hp-only and an explicit hr-only
    pair(tmp_path, "C", "dqn", seeds, offset=3)
    for s in seeds:
        write_run(tmp_path, "D", "pbrs-ppo", s, STEPS, curve(0, 100, 2.5, s + 7), domain="grid")
        write_run(tmp_path, "D", "h-ppo", s, STEPS, curve(0, 100, 3.5, s + 8), tag="hp-only", domain="grid")
        write_run(tmp_path, "C", "h-dqn", s, STEPS, curve(0, 100, 3, s + 9), tag="hp-only")
        write_run(tmp_path, "C", "h-dqn", s, STEPS, curve(0, 100, 2.2, s + 10), tag="hr-only")
    res = report.build(tmp_path, n_boot=NB, figures=False)
    out = Path(res["out"])
    rows = {(r["Task"], r["Pair"], r["Variant"]): r["Method"] for r in read_csv(out / "table_ablation_matrix.csv")}
    assert rows == {
        ("C", "DQN→H-DQN", "none (the base)"): "dqn", ("C", "DQN→H-DQN", "HP only"): "h-dqn+hp-only",
        ("C", "DQN→H-DQN", "HR only"): "h-dqn+hr-only", ("C", "DQN→H-DQN", "HP+HR"): "h-dqn",
        ("D", "A2C→H-A2C", "none (the base)"): "a2c", ("D", "A2C→H-A2C", "HP only"): "not run",
        ("D", "A2C→H-A2C", "HR only"): "not run", ("D", "A2C→H-A2C", "HP+HR"): "h-a2c",
        ("D", "PPO→H-PPO", "none (the base)"): "ppo", ("D", "PPO→H-PPO", "HP only"): "h-ppo+hp-only",
        ("D", "PPO→H-PPO", "HR only"): "pbrs-ppo", ("D", "PPO→H-PPO", "HP+HR"): "h-ppo"}
    full = read_csv(out / "table_ablation_matrix.csv")
    hp = next(r for r in full if r["Task"] == "D" and r["Variant"] == "HP only" and r["Pair"] == "PPO→H-PPO")
    assert hp["n"] == "5" and float(hp["ΔSteps80 %"]) > 0 and hp["Holm family (m)"].startswith("ablation")
    assert {r["Pair"] for r in read_csv(out / "table3b.csv")} == {"PPO→H-PPO", "A2C→H-A2C"}
    assert [r["Pair"] for r in read_csv(out / "table3e.csv")] == ["DQN→H-DQN"]
    md = (out / "table_ablation_matrix.md").read_text()
    assert md.count("#### ") == 3
