"""results/unseen: the zero-vs-shrink measurement (analyse.py) and the causes probe (causes.py)."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import copy_committed_runs

REPO = Path(__file__).resolve().parents[1]
FOLDER = REPO / "results" / "unseen"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"unseen_{name}", FOLDER / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def causes():
    return _load("causes")


@pytest.fixture(scope="module")
def analyse():
    return _load("analyse")


def _probe(n: int = 600, seed: int = 0) -> dict[str, np.ndarray]:
    """Probed decisions where sama and danda share a dominant -Var[delta] and nothing else."""
    rs = np.random.RandomState(seed)
    var = rs.gamma(2.0, 2.0, n)
    violation, a_hat = 0.1 * rs.random_sample(n), 0.1 * rs.standard_normal(n)
    count = rs.randint(0, 3, n).astype(np.float64)
    raw = np.stack([-var - violation, rs.standard_normal(n), 1 / np.sqrt(count + 1), a_hat - 0.5 * var], 1)
    z = (raw - raw.mean(0)) / raw.std(0)
    cols = {"step": np.arange(n) * 25.0, "action": np.zeros(n), "beta": np.full(n, 0.6), "count": count,
            "var_delta": var, "a_hat": a_hat}
    cols.update({f"raw_{k}": raw[:, i] for i, k in enumerate(("sama", "dana", "bheda", "danda"))})
    cols.update({f"z_{k}": z[:, i] for i, k in enumerate(("sama", "dana", "bheda", "danda"))})
    return cols


def test_undoing_the_shared_variance_separates_sama_and_danda(causes):
    r = {name: causes.correlations(t) for name, t in causes.readings(_probe()).items()}
    assert r["as run"]["r_sama_danda"] > 0.9                  # one signal: the variance they share
    assert abs(r["no shared variance"]["r_sama_danda"]) < 0.2   # violation and A_hat are independent here
    assert r["no shared variance"]["r_dana_bheda"] == r["as run"]["r_dana_bheda"]   # the others as run


def test_the_readings_keep_what_they_say(causes):
    cols = _probe()
    got = causes.readings(cols)
    assert len(got["visited only"]) == int(np.sum(cols["count"] > 0))
    assert np.abs(got["as run"]).max() <= 1.0 and np.abs(got["no clip"]).max() > 1.0
    ramp = np.linspace(0.0, 50.0, 400)[:, None] * np.ones((1, 4))
    w = causes._windowed_z(ramp, 20)[100:]
    np.testing.assert_allclose(w, np.broadcast_to(w[0], w.shape), rtol=1e-6)             # a steady ramp reads the same in every window
    z = causes._running_z(ramp)[100:]
    np.testing.assert_allclose(z, np.sqrt(3.0), rtol=0.02)       # x_t against the mean x_t / 2, sd x_t / sqrt 12


def test_a_probe_file_reads_back_and_is_the_same_bytes_each_time(causes, tmp_path):
    cols = _probe(50)
    rows = [{f: cols[f][i] for f in causes.FIELDS} for i in range(50)]
    causes.save(rows, 1, tmp_path / "a.csv.gz")
    causes.save(rows, 1, tmp_path / "b.csv.gz")
    assert (tmp_path / "a.csv.gz").read_bytes() == (tmp_path / "b.csv.gz").read_bytes()
    repeats, back = causes.load(tmp_path / "a.csv.gz")
    assert repeats == 1
    for f in causes.FIELDS:
        np.testing.assert_array_equal(back[f], cols[f])


def test_shrink_against_zero_reads_sooner_as_positive(analyse, monkeypatch):
    monkeypatch.setattr(analyse, "marks", lambda: {t: {"threshold": 1.0} for t in analyse.UNSEEN_TASKS})
    task = next(iter(analyse.UNSEEN_TASKS))
    terms = {c: 0.0 for c in analyse.TERM_COLS} | {"r_dana_bheda": -0.9}
    rows = [{"task": task, "reading": r, "seed": s, "steps_to_80": (100.0 if r == "zero" else 50.0) + s,
             "steps_first_eval": 0.0, "final_score": 10.0 + s + (r == "shrink"), "decisions": 10, **terms,
             "repeats_powered": math.nan} for r in ("zero", "shrink") for s in range(5)]
    summary, compare = analyse.summaries(rows)
    assert [s["merged_pairs"] for s in summary] == [1, 1]
    (c,) = compare
    assert c["d_steps_pct"] == pytest.approx((102 - 52) / 102 * 100)
    assert c["d_final_pct"] == pytest.approx(1 / 12 * 100)


def test_the_committed_unseen_report_rebuilds_byte_for_byte(analyse, tmp_path):
    committed = FOLDER / "report" / "unseen.csv"
    if not committed.is_file():
        pytest.skip("no zero-vs-shrink report committed yet")
    runs = tmp_path / "runs"
    copy_committed_runs(FOLDER, runs, ("config.json", "evals.csv", "summary.json", analyse.COMPONENTS_FILE))
    assert analyse.main(["--runs", str(runs), "--out", str(tmp_path / "report")]) == 0
    for f in sorted((FOLDER / "report").iterdir()):
        if not f.name.startswith("causes"):          # causes* are the probe's (the next test)
            assert (tmp_path / "report" / f.name).read_bytes() == f.read_bytes(), f.name


def test_the_committed_causes_table_rebuilds_byte_for_byte(causes, tmp_path):
    if not (FOLDER / "report" / "causes.csv").is_file():
        pytest.skip("no causes table committed yet")
    assert causes.main(["--out", str(tmp_path)]) == 0
    for name in ("causes.csv", "causes.md", "causes_runs.csv"):
        assert (tmp_path / name).read_bytes() == (FOLDER / "report" / name).read_bytes(), name


def test_the_probe_runs_repeat_the_powered_runs(causes):
    """The probe only reads: where the powered study ran the probe's seed, the probe's run repeated it."""
    import csv
    path = FOLDER / "report" / "causes_runs.csv"
    if not path.is_file():
        pytest.skip("no causes table committed yet")
    rows = list(csv.DictReader(path.open()))
    assert rows and all(int(r["repeats_powered"]) != 0 for r in rows)
    assert sum(int(r["repeats_powered"]) == 1 for r in rows) >= 2
