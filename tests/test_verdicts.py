"""protocol/verdicts.py: the verdict words, the Welch power and the detectable change, and the
steps endpoint's second reading (first evaluation at or above the mark)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from protocol import endpoints as ep
from protocol import verdicts as vd
from protocol.stats import welch_p


def test_verdict_words():
    assert vd.verdict(10.0, 50.0, 0.01, 29.4) == "shown, consistent with"
    assert vd.verdict(10.0, 50.0, 0.2, 29.4) == "consistent with"          # adjusted p too large
    assert vd.verdict(-5.0, 20.0, 0.01, 29.4) == "refuted"                 # 0 inside: not shown
    assert vd.verdict(40.0, 70.0, 0.001, 29.4) == "shown, refuted"          # shown, but larger
    assert vd.verdict(-40.0, -10.0, 0.001, 29.4) == "shown, refuted"        # shown the other way
    assert vd.verdict(-30.0, 29.4, None, 29.4) == "consistent with"         # the bound counts as inside
    assert vd.verdict(float("nan"), 1.0, 0.01, 29.4) == ""


def test_welch_power_matches_a_simulation_with_unequal_arms():
    rs = np.random.RandomState(1)
    nb, nh, delta, sb, sh, alpha = 8, 14, 1.2, 1.0, 1.6, 0.05 / 5
    hits = sum(welch_p(rs.normal(delta, sb, nb), rs.normal(0.0, sh, nh)) < alpha for _ in range(4000))
    assert abs(hits / 4000 - vd.welch_power(delta, sb, sh, nb, nh, alpha)) < 0.025


def test_detectable_change_has_the_power_and_shrinks_with_seeds():
    d10 = vd.detectable(15000.0, 11000.0, 10, 10, 0.05 / 15)
    assert vd.welch_power(d10, 15000.0, 11000.0, 10, 10, 0.05 / 15) == pytest.approx(0.8, abs=1e-6)
    d40 = vd.detectable(15000.0, 11000.0, 40, 40, 0.05 / 15)
    assert d40 < d10 / 1.9                                    # about 1/sqrt(4), a little more (df)
    assert vd.detectable(15000.0, 11000.0, 10, 10, 0.05) < d10  # a looser level detects less


def test_the_plan_and_the_report_compute_one_power():
    """results/powered/plan.py (equal arms) and protocol/verdicts.py give the same figure."""
    import importlib.util
    from pathlib import Path
    spec = importlib.util.spec_from_file_location(
        "powered_plan", Path(__file__).resolve().parents[1] / "results" / "powered" / "plan.py")
    plan = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plan)
    for n in (5, 17, 45):
        assert vd.welch_power(9287.0, 15290.0, 11107.0, n, n, 0.05 / 3) == pytest.approx(
            plan.welch_power(9287.0, 15290.0, 11107.0, n, 0.05 / 3), rel=1e-12)


def test_first_evaluation_reading_does_not_interpolate():
    steps = np.array([0, 1000, 2000, 3000])
    returns = np.array([0.0, 0.5, 0.9, 1.0])
    assert ep.steps_first_evaluation(steps, returns, 0.8, 3000) == (2000.0, True)
    interp, _ = ep.steps_to_threshold(steps, returns, 0.8, 3000)
    assert interp == pytest.approx(1750.0)
    assert ep.steps_first_evaluation(steps, returns, 2.0, 3000) == (3000.0, False)
    assert ep.steps_first_evaluation(steps, returns, 0.0, 3000) == (0.0, True)


def _comparison(**over) -> dict:
    c = {"task": "T", "pair": "PPO→H-PPO", "family": "primary", "holm_m": 3, "n_base": 10, "n_h": 10,
         "base": "ppo", "method": "h-ppo"}
    for short, mean, se in (("steps", 60000.0, 3000.0), ("final", 0.9, 0.02)):
        c.update({f"n_base_{short}": 10, f"n_h_{short}": 10, f"base_{short}_mean": mean,
                  f"base_{short}_se": se, f"h_{short}_se": se})
    c.update({"d_steps_pct": 20.0, "d_steps_lo": 5.0, "d_steps_hi": 35.0, "holm_p_steps": 0.01,
              "d_final_pct": 1.0, "d_final_lo": -2.0, "d_final_hi": 4.0, "holm_p_final": 1.0})
    c.update(over)
    return c


def test_pair_row_figures():
    c = _comparison()
    first_b = [60000.0 + 1000 * k for k in range(10)]
    first_h = [45000.0 + 1000 * k for k in range(10)]
    r = vd.pair_row(c, first_b, first_h, (29.4, 6.7), n_boot=500)
    assert r["verdict_steps"] == "shown, consistent with"
    assert r["verdict_final"] == "refuted"
    sd = 3000.0 * math.sqrt(10)
    assert r["detectable_steps_pct"] == pytest.approx(100 * vd.detectable(sd, sd, 10, 10, 0.05 / 3) / 60000.0)
    assert r["power_steps_at_paper"] == pytest.approx(vd.welch_power(0.294 * 60000.0, sd, sd, 10, 10, 0.05 / 3))
    med_b, med_h = np.median(first_b), np.median(first_h)
    assert r["d_first_pct"] == pytest.approx((med_b - med_h) / med_b * 100)
    assert r["d_first_lo"] < r["d_first_pct"] < r["d_first_hi"]
    assert r["alpha"] == pytest.approx(0.05 / 3)


def test_cpu_kinds_say_when_arms_differ_or_were_not_recorded():
    assert vd.cpu_kinds(["AVX2", "AVX2"], ["AVX2"]) == "AVX2"
    assert vd.cpu_kinds(["AVX2"], ["AVX512"]) == "base AVX2; H AVX512"
    assert vd.cpu_kinds(["not recorded"], ["not recorded"]) == "not recorded"
    assert vd.cpu_kinds(["AVX2", "not recorded"], ["AVX2"]) == "partly not recorded"
    assert ep.cpu_capability({}) == "not recorded"
    assert ep.cpu_capability({"machine": {"cpu_capability": "AVX512"}}) == "AVX512"


def test_the_small_studys_verdicts_follow_from_its_comparisons():
    """results/small/report: each verdict row's words and power from comparisons.csv's numbers."""
    import csv
    from pathlib import Path
    rep = Path(__file__).resolve().parents[1] / "results" / "small" / "report"
    comps = {(r["task"], f"{r['base'].upper()}→{r['method'].upper()}"): r
             for r in csv.DictReader((rep / "comparisons.csv").open()) if r["kind"] == "pair"}
    rows = list(csv.DictReader((rep / "table_verdicts.csv").open()))
    assert {(r["task"], r["pair"]) for r in rows} == set(comps)
    for r in rows:
        c = comps[(r["task"], r["pair"])]
        f = lambda k: float(r[k]) if r[k] else float("nan")           # noqa: E731
        assert r["verdict_steps"] == vd.verdict(float(c["d_steps_lo"]), float(c["d_steps_hi"]),
                                                float(c["holm_p_steps"]), f("paper_steps_pct"))
        m, nb, nh = int(c["holm_m"]), int(c["n_base_steps"]), int(c["n_h_steps"])
        sd_b, sd_h = float(c["base_steps_se"]) * nb ** 0.5, float(c["h_steps_se"]) * nh ** 0.5
        assert f("detectable_steps_pct") == pytest.approx(
            100 * vd.detectable(sd_b, sd_h, nb, nh, 0.05 / m) / float(c["base_steps_mean"]), rel=1e-9)
