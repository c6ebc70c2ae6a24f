"""Endpoints of Sec. V-D on hand-made curves, and the synthetic run folders the other protocol tests use
(written exactly in the format of runkeeper/runlog.py)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from protocol import endpoints as ep
from runkeeper.runlog import EVAL_FIELDS, run_dir


def write_run(out, task, algo, seed, steps, returns, tag="", domain="classic", budget=None, wall_s=1.0,
              early_stopped=False, finished=True, extra_args=None):
    """A run folder as runkeeper/runlog.py writes it: config.json, evals.csv, train.csv, summary.json."""
    d = run_dir(out, task, algo, seed, tag)
    d.mkdir(parents=True, exist_ok=True)
    budget = int(budget if budget is not None else steps[-1])
    args = {"algo": algo, "env": task, "seed": seed, "tag": tag, "total_steps": budget, "device": "cpu",
            **(extra_args or {})}
    (d / "config.json").write_text(json.dumps({"args": args, "task": {"name": task, "domain": domain}}))
    with open(d / "evals.csv", "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(EVAL_FIELDS)
        for s, r in zip(steps, returns):
            w.writerow([int(s), float(r), 0.0, 5, 0.0, 0.1, 100, 0.01])
    (d / "train.csv").write_text("step,episode_return,episode_length,sps\n")
    if finished:
        summary = {"status": "finished", "reason": "", "final_score": float(np.mean(returns[-5:])), "budget": budget,
                   "budget_used": int(steps[-1]), "early_stopped": early_stopped, "wall_s": wall_s,
                   "evaluations": len(steps), "algo": algo, "task": task, "seed": seed}
        (d / "summary.json").write_text(json.dumps(summary))
    return d


# --------------------------------------------------------------------------------------------

def test_interpolated_crossing():
    steps = np.array([0, 100, 200, 300])
    rets = np.array([0.0, 2.0, 6.0, 10.0])
    # threshold 4 is crossed halfway between 100 (2.0) and 200 (6.0)
    assert ep.steps_to_threshold(steps, rets, 4.0, 1000) == (150.0, True)
    # exactly on a checkpoint
    assert ep.steps_to_threshold(steps, rets, 6.0, 1000) == (200.0, True)
    # already at the first evaluation
    assert ep.steps_to_threshold(steps, rets, -1.0, 1000) == (0.0, True)


def test_never_crossed_gets_full_budget():
    assert ep.steps_to_threshold(np.array([0, 10, 20]), np.array([0.0, 1.0, 2.0]), 5.0, 500) == (500.0, False)


def test_threshold_rule_on_negative_returns_like_pong():
    # baseline goes from -21 to a flat -1 at the end: plateau -1, threshold -21 + 0.8 * 20 = -5
    curve = np.concatenate([np.linspace(-21, -1, 11), np.full(9, -1.0)])
    thr = ep.threshold_from_curve(curve)
    assert thr.s0 == -21.0
    assert thr.plateau == pytest.approx(-1.0)
    assert thr.value == pytest.approx(-5.0)
    assert not thr.degenerate
    steps = np.arange(20) * 10.0
    # -21 + 2k crosses -5 at k = 8 exactly (step 80)
    assert ep.steps_to_threshold(steps, curve, thr.value, 190)[0] == pytest.approx(80.0)


def test_plateau_is_mean_of_moving_average_over_last_tenth():
    curve = np.arange(20, dtype=float)          # k = 2: ma[-2:] = (17.5, 18.5) -> plateau 18
    thr = ep.threshold_from_curve(curve)
    assert thr.plateau == pytest.approx(18.0)
    assert thr.value == pytest.approx(0.8 * 18.0)
    np.testing.assert_allclose(ep.moving_average(np.array([1.0, 3.0, 5.0]), 2), [1.0, 2.0, 4.0])


def test_degenerate_threshold_is_flagged():
    thr = ep.threshold_from_curve(np.array([5.0, 4.0, 3.0, 3.0]))
    assert thr.degenerate and thr.value <= thr.s0


def test_final_score_and_stability():
    assert ep.final_score(np.arange(10.0)) == pytest.approx(7.0)      # mean of 5..9
    assert ep.final_score(np.array([1.0, 3.0])) == pytest.approx(2.0)  # fewer than five: all of them
    x = [1.0, 2.0, 3.0]
    assert ep.stability(x) == pytest.approx(1.0 / 2.0)
    assert ep.stability([-1.0, -2.0, -3.0]) == pytest.approx(0.5)      # |mean| for negative scores
    assert np.isnan(ep.stability([1.0, -1.0]))                           # mean 0: undefined
    assert np.isnan(ep.stability([3.0]))


def test_load_run_and_early_stopped_seed_matrix(tmp_path):
    write_run(tmp_path, "T", "ppo", 0, [0, 10, 20, 30, 40], [0, 1, 2, 3, 4], budget=40)
    write_run(tmp_path, "T", "ppo", 7, [0, 10, 20], [0, 2, 2], budget=40, early_stopped=True)
    write_run(tmp_path, "T", "ppo", 13, [0, 10], [0, 1], finished=False)
    runs, left = ep.discover(tmp_path)
    assert [r.seed for r in runs] == [0, 7]
    assert len(left) == 1 and "no summary.json" in left[0]
    grid, values = ep.seed_matrix(runs)
    np.testing.assert_array_equal(grid, [0, 10, 20, 30, 40])
    np.testing.assert_array_equal(values[1], [0, 2, 2, 2, 2])            # carried forward to the budget
    thr = ep.baseline_threshold(runs)
    row = ep.run_endpoints(runs[1], thr)
    assert row["early_stopped"] and row["budget"] == 40 and row["budget_used"] == 20
    # the early-stopped seed never reached the threshold (mean plateau 3.0 -> 2.4): full budget
    assert thr.value == pytest.approx(0.8 * 3.0)
    assert row["steps_to_80"] == 40 and not row["crossed"]


def test_six_and_eight_column_evals_read_alike(tmp_path):
    """evals.csv before eval_steps/eval_s (six columns), widened on resume (old rows' new fields
    empty) and as written now (eight): the same curve, the same run record."""
    steps, returns = [0, 10, 20], [0.0, 1.0, 3.0]
    eight = write_run(tmp_path / "eight", "T", "ppo", 0, steps, returns)
    text = (eight / "evals.csv").read_text().splitlines()
    six = write_run(tmp_path / "six", "T", "ppo", 0, steps, returns)
    (six / "evals.csv").write_text("".join(",".join(line.split(",")[:6]) + "\n" for line in text))
    widened = write_run(tmp_path / "widened", "T", "ppo", 0, steps, returns)
    (widened / "evals.csv").write_text("\n".join([text[0], *(",".join(line.split(",")[:6]) + ",,"
                                                            for line in text[1:3]), text[3]]) + "\n")
    assert (six / "evals.csv").read_text().splitlines()[0] == "step,return_mean,return_std,episodes,beta,wall_s"
    for d in (six, widened, eight):
        got_steps, got = ep.read_evals(d / "evals.csv", problems := [])
        np.testing.assert_array_equal(got_steps, steps)
        np.testing.assert_array_equal(got, returns)
        assert problems == []
        np.testing.assert_array_equal(ep.load_run(d).returns, returns)


def test_half_written_evals_row_is_ignored(tmp_path):
    d = write_run(tmp_path, "T", "ppo", 0, [0, 10], [0.0, 1.0])
    with open(d / "evals.csv", "a") as fh:
        fh.write("20,")                                                   # a killed writer's last line
    steps, rets = ep.read_evals(d / "evals.csv")
    np.testing.assert_array_equal(steps, [0, 10])


def test_non_finite_rows_failed_and_short_runs(tmp_path):
    d = write_run(tmp_path, "T", "ppo", 0, [0, 10, 20, 30], [0.0, 1.0, 2.0, 3.0])
    text = (d / "evals.csv").read_text().replace("\n10,1.0,", "\n10,nan,").replace("\n30,3.0,", "\n30,inf,")
    (d / "evals.csv").write_text(text)
    problems = []
    steps, rets = ep.read_evals(d / "evals.csv", problems)
    np.testing.assert_array_equal(steps, [0, 20])
    np.testing.assert_array_equal(rets, [0.0, 2.0])
    assert len(problems) == 2 and all("not a finite number" in p for p in problems)
    assert len(ep.load_run(d).dropped) == 2
    f = write_run(tmp_path, "T", "ppo", 7, [0, 10], [0.0, 1.0])
    (f / "summary.json").write_text(json.dumps({"status": "failed", "reason": "diverged"}))
    with pytest.raises(ep.RunFolderError, match="status 'failed'.*diverged"):
        ep.load_run(f)
    (f / "summary.json").write_text("[]")
    with pytest.raises(ep.RunFolderError, match="JSON list, expected an object"):
        ep.load_run(f)
    runs = [ep.load_run(write_run(tmp_path, "U", "ppo", s, np.arange(0, 110, 10), np.arange(11.0))) for s in (0, 7, 13)]
    runs.append(ep.load_run(write_run(tmp_path, "U", "ppo", 21, np.arange(0, 60, 10), np.arange(6.0))))
    runs.append(ep.load_run(write_run(tmp_path, "U", "ppo", 42, np.arange(0, 70, 10), np.arange(7.0),
                                      early_stopped=True, budget=100)))
    kept, left, flagged = ep.screen_lengths(runs)
    assert sorted(r.seed for r in kept) == [0, 7, 13, 42]
    assert len(left) == 1 and "U/ppo/seed21" in left[0] and "end at step 50" in left[0]
    assert len(flagged) == 1 and "seed42" in flagged[0]
    # most seeds early-stopped, at different steps: the full-length ones are the reference, not the median
    many = [ep.load_run(write_run(tmp_path, "V", "ppo", s, np.arange(0, e + 1, 10), np.arange(e // 10 + 1.0),
                                  early_stopped=e < 100, budget=100)) for s, e in ((0, 50), (7, 60), (13, 70), (21, 100),
                                                                                   (42, 100))]
    kept, left, flagged = ep.screen_lengths(many)
    assert len(kept) == 5 and not left and len(flagged) == 3
