"""The committed results bundle (results/small, README "Results"): the report rebuilt from the
committed run folders gives the committed tables byte for byte, and every committed run is one the
study's command would have made (same flags as ``--protocol small``, finished, from a commit whose
numbers the golden runs pin)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from protocol import grid, report

ROOT = Path(__file__).resolve().parents[1]
BUNDLE = ROOT / "results" / "small"
TABLES = ("table2_aggregate.csv", "table3_domains.csv", "table_tests.csv", "table_ablation.csv", "per_run.csv",
          "table_vs_paper.csv")

pytestmark = pytest.mark.skipif(not (BUNDLE / "report").is_dir(), reason="no results bundle committed")


def test_the_report_rebuilt_from_the_committed_runs_gives_the_committed_tables(tmp_path):
    report.build(BUNDLE, tmp_path, figures=False)
    for name in TABLES:
        committed = BUNDLE / "report" / name
        assert committed.exists(), f"{name} is missing from the bundle: python run.py --report results/small"
        assert (tmp_path / name).read_text() == committed.read_text(), (
            f"{name} differs from a fresh report of results/small: rerun "
            "python run.py --report results/small --report-out results/small/report and commit it")


def test_every_committed_run_is_a_finished_run_of_the_small_protocol():
    jobs, _ = grid.protocol_jobs("small", None, ())
    expected = {job.folder(BUNDLE): job for job in jobs}
    folders = [p.parent for p in BUNDLE.glob("*/*/seed*/config.json")]
    assert folders, "results/small holds no run"
    for folder in folders:
        job = expected.get(folder)
        assert job is not None, f"{folder} is not a run of --protocol small"
        summary = folder / "summary.json"
        if summary.exists():                      # an unfinished run may sit there while the study goes on
            status = json.loads(summary.read_text()).get("status")
            if status == "finished":
                assert grid.done_status(job, BUNDLE) == (True, ""), folder
            assert (folder / "evals.csv").exists()


#: commits older than the golden runs (tests/golden/, added by 273e1f4) whose numbers are known to be
#: theirs: 273e1f4 added only the golden files on top of f5708ad
BEFORE_GOLDEN = {"f5708ad953ce80f1a0f19bde4af200a1b1f43c50"}


def _git(*args: str) -> str | None:
    import subprocess
    try:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def test_every_committed_run_comes_from_code_that_computes_the_golden_numbers():
    """A run is kept only if the golden runs of its algorithm are unchanged between its commit and
    HEAD: a commit that changes an algorithm's numbers re-records its golden files, and then the
    runs made before it must be rerun (issue: every run of the bundle from code with the same numbers)."""
    if _git("rev-parse", "HEAD") is None:
        pytest.skip("not a git checkout")
    cases = sorted(p.name for p in (ROOT / "tests" / "golden").iterdir() if p.is_dir())
    checked = {}
    for cfg in sorted(BUNDLE.glob("*/*/seed*/config.json")):
        meta = json.loads(cfg.read_text())
        commit = str(meta.get("git_commit", "")).split("+")[0]
        algo = meta["args"]["algo"]
        key = (commit, algo)
        if key in checked:
            continue
        assert _git("cat-file", "-e", commit + "^{commit}") is not None, f"{cfg}: commit {commit!r} is unknown"
        mine = [c for c in cases if c.startswith(algo + "-")]
        assert mine, f"no golden run pins {algo}"
        for case in mine:
            if _git("cat-file", "-e", f"{commit}:tests/golden/{case}") is None:
                assert commit in BEFORE_GOLDEN, f"{cfg}: {commit[:7]} predates the golden runs and is not verified"
                continue
            changed = _git("diff", "--name-only", commit, "HEAD", "--", f"tests/golden/{case}")
            assert changed == "", f"{cfg}: {algo}'s numbers changed after {commit[:7]} ({changed.split()}); rerun it"
        checked[key] = True
