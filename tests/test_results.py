"""The committed results bundle (results/small, README "Results", docs/results.md): the report rebuilt from the
committed run folders gives the committed tables byte for byte, and every committed run is one the
study's command would have made (same flags as ``--protocol small``, finished, from a commit whose
numbers the golden runs pin).  The figures docs/results.md and README quote from the report's tables
and from the dry run are checked by tests/test_diagnosis.py, through the marker beside each."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))                      # python tests/test_results.py --write

from protocol import grid, report  # noqa: E402
from protocol.jobs import done_status  # noqa: E402
from protocol.studies import protocol_jobs  # noqa: E402
BUNDLE = ROOT / "results" / "small"
TABLES = ("table2_aggregate.csv", "table3_domains.csv", "table_tests.csv", "table_ablation.csv", "per_run.csv",
          "table_vs_paper.csv")

pytestmark = pytest.mark.skipif(not (BUNDLE / "report").is_dir(), reason="no results bundle committed")


def _git(*args: str) -> str | None:
    import subprocess
    try:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def committed_runs(tmp_path: Path) -> Path:
    """A copy of the run files git tracks under results/small (a study running into that folder
    adds untracked runs, which the committed report does not hold); results/small itself outside
    a git checkout."""
    listed = _git("ls-files", "--", "results/small")
    if listed is None:
        return BUNDLE
    root = tmp_path / "runs"
    for rel in listed.splitlines():
        if rel.startswith("results/small/report/"):
            continue
        dest = root / Path(rel).relative_to("results/small")
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes((ROOT / rel).read_bytes())
    return root


def test_the_report_rebuilt_from_the_committed_runs_gives_the_committed_tables(tmp_path):
    report.build(committed_runs(tmp_path), tmp_path / "report", figures=False)
    for name in TABLES:
        committed = BUNDLE / "report" / name
        assert committed.exists(), f"{name} is missing from the bundle: python run.py --report results/small"
        assert (tmp_path / "report" / name).read_text() == committed.read_text(), (
            f"{name} differs from a fresh report of results/small: rerun "
            "python run.py --report results/small --report-out results/small/report and commit it")


def test_every_committed_run_is_a_finished_run_of_the_small_protocol():
    jobs, _ = protocol_jobs("small", None, ())
    expected = {job.folder(BUNDLE): job for job in jobs}
    listed = _git("ls-files", "--", "results/small")
    if listed is None:                             # not a git checkout: every folder there
        folders = [p.parent for p in BUNDLE.glob("*/*/seed*/config.json")]
    else:                                          # the committed runs, not a running study's others
        folders = [(ROOT / rel).parent for rel in listed.splitlines() if rel.endswith("/config.json")]
    assert folders, "results/small holds no run"
    for folder in folders:
        job = expected.get(folder)
        assert job is not None, f"{folder} is not a run of --protocol small"
        summary = folder / "summary.json"
        if summary.exists():                      # an unfinished run may sit there while the study goes on
            status = json.loads(summary.read_text()).get("status")
            if status == "finished":
                assert done_status(job, BUNDLE) == (True, ""), folder
            assert (folder / "evals.csv").exists()


#: commits older than the golden runs (tests/golden/, added by 273e1f4) whose numbers are known to be
#: theirs: 273e1f4 added only the golden files on top of f5708ad
BEFORE_GOLDEN = {"f5708ad953ce80f1a0f19bde4af200a1b1f43c50"}


def _golden_rows(text: str) -> tuple[list[str], list[list[str]]]:
    import csv
    import io
    rows = list(csv.reader(io.StringIO(text)))
    return (rows[0], rows[1:]) if rows else ([], [])


def _same_numbers(old: str, new: str) -> bool:
    """The columns both versions of a golden CSV hold are equal (a column added later is not a change
    of numbers; the time columns are not recorded)."""
    (h_old, r_old), (h_new, r_new) = _golden_rows(old), _golden_rows(new)
    common = [c for c in h_old if c in h_new]
    if not common or len(r_old) != len(r_new):
        return False
    io_, in_ = [h_old.index(c) for c in common], [h_new.index(c) for c in common]
    return all([a[i] for i in io_] == [b[j] for j in in_] for a, b in zip(r_old, r_new))


def test_every_committed_run_comes_from_code_that_computes_the_golden_numbers():
    """A run is kept only if the golden runs of its algorithm give the same numbers at its commit and
    at HEAD: a commit that changes an algorithm's numbers re-records its golden files, and then the
    runs made before it must be rerun (every run of the bundle from code with the same numbers)."""
    if _git("rev-parse", "HEAD") is None:
        pytest.skip("not a git checkout")
    cases = sorted(p.name for p in (ROOT / "tests" / "golden").iterdir() if p.is_dir())
    checked = set()
    for cfg in sorted(BUNDLE.glob("*/*/seed*/config.json")):
        meta = json.loads(cfg.read_text())
        commit = str(meta.get("git_commit", "")).split("+")[0]
        algo = meta["args"]["algo"]
        if (commit, algo) in checked:
            continue
        assert _git("cat-file", "-e", commit + "^{commit}") is not None, f"{cfg}: commit {commit!r} is unknown"
        mine = [c for c in cases if c.startswith(algo + "-")]
        assert mine, f"no golden run pins {algo}"
        verified = 0                     # a case recorded after the run's commit cannot speak for it
        for case in mine:
            for name in ("evals.csv", "train.csv"):
                old = _git("show", f"{commit}:tests/golden/{case}/{name}")
                if old is None:
                    continue
                now = (ROOT / "tests" / "golden" / case / name).read_text()
                assert _same_numbers(old, now), f"{cfg}: {algo}'s numbers ({case}/{name}) changed after {commit[:7]}; rerun it"
                verified += 1
        assert verified or commit in BEFORE_GOLDEN, f"{cfg}: {commit[:7]} predates the golden runs and is not verified"
        checked.add((commit, algo))


MARK = "<!-- results table: results/small/report/table_vs_paper.md (python tests/test_results.py --write) -->"


def committed_table() -> list[str]:
    """The table rows of the committed table_vs_paper.md (its title line left out)."""
    lines = (BUNDLE / "report" / "table_vs_paper.md").read_text().splitlines()
    return [ln for ln in lines if ln.startswith("|")]


def readme_table(text: str) -> tuple[int, int]:
    """(first, end) line indices of the table under MARK in README.md."""
    lines = text.splitlines()
    first = lines.index(MARK) + 1
    end = first
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return first, end


def test_the_readme_results_table_is_the_committed_report_table():
    text = (ROOT / "README.md").read_text()
    assert MARK in text, "README 'Results' lost its table marker"
    first, end = readme_table(text)
    assert text.splitlines()[first:end] == committed_table(), (
        "README 'Results' differs from results/small/report/table_vs_paper.md: python tests/test_results.py --write")


def quick_start_section(text: str) -> str:
    return text.split("## Quick start", 1)[1].split("\n## ", 1)[0]


def quick_start_claims(text: str) -> list[tuple[str, dict]]:
    """Each run.py line README's quick start shows, as (the line, what it states): algo, task, seed,
    final score, steps, seconds and the run folder below results/."""
    import re
    section = quick_start_section(text)
    pattern = re.compile(r"^(\S+) on (\S+), seed (\d+): final score (\S+) after (\d+) steps \(([\d.]+) s\); "
                         r"run folder: \S*?(results/\S+)$")
    return [(m.group(0), dict(algo=m.group(1), task=m.group(2), seed=int(m.group(3)), score=m.group(4),
                              steps=int(m.group(5)), seconds=m.group(6), folder=m.group(7)))
            for m in map(pattern.match, section.splitlines()) if m]


def test_the_quick_start_shows_what_its_committed_runs_printed():
    """README's quick start quotes run.py's last line for each of its commands; the numbers must be
    those of the committed run (summary.json) and the command above it must be that run's."""
    text = (ROOT / "README.md").read_text()
    claims = quick_start_claims(text)
    assert len(claims) >= 2, "README's quick start lost its base and H-variant output lines"
    commands = " ".join(quick_start_section(text).split())
    for line, c in claims:
        folder = ROOT / c["folder"]
        assert (folder / "summary.json").exists(), f"quick start: {c['folder']} is not a committed run ({line})"
        summary = json.loads((folder / "summary.json").read_text())
        args = json.loads((folder / "config.json").read_text())["args"]
        assert (args["algo"], args["seed"]) == (c["algo"], c["seed"]), line
        assert f"{summary['final_score']:.2f}" == c["score"], (line, summary["final_score"])
        assert summary["budget_used"] == c["steps"], line
        assert f"{summary['wall_s']:.1f}" == c["seconds"], line
        command = (f"python run.py --algo {c['algo']} --env {c['task']} --seed {c['seed']} "
                   f"--total-steps {c['steps']}")
        assert command in commands, f"quick start: no command {command!r} for {line}"


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        path = ROOT / "README.md"
        lines = path.read_text().splitlines()
        first, end = readme_table("\n".join(lines))
        lines[first:end] = committed_table()
        path.write_text("\n".join(lines) + "\n")
        print(f"README.md: the Results table rewritten from {BUNDLE / 'report' / 'table_vs_paper.md'}")
