#!/usr/bin/env python
"""Rebuild the committed results bundle (results/small) from the finished runs of the study.

    python results/bundle.py             # copy, rebuild the report, rewrite README's table, git add
    python results/bundle.py --dry-run   # only list the runs it would bundle

A study runs into results/small, where its unfinished runs, checkpoints and train.csv files sit
beside the finished ones. The bundle holds, for every finished run of ``--protocol small``, its
config.json, evals.csv and summary.json, plus the audit trail of seed 0 of each primary pair's
H-variant (Fig. 1 is drawn from it). A method enters only when all its seeds and all its base's
seeds have finished, so the grid can be running beside it (``--partial`` lifts that). The report is built from a copy of exactly those files,
so it is the report a clean clone rebuilds (tests/test_results.py checks that, byte for byte).
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocol import report  # noqa: E402
from protocol.jobs import done_status  # noqa: E402
from protocol.studies import protocol_jobs  # noqa: E402

BUNDLE = ROOT / "results" / "small"
RUN_FILES = ("config.json", "evals.csv", "summary.json")


def finished_runs(root: Path = BUNDLE, partial: bool = False) -> list[Path]:
    """The folders of the finished runs of ``--protocol small`` under ``root``: by default only those
    of complete methods, i.e. every seed of the method finished, and every seed of its base too (a
    method compared against a half-run baseline would put a premature number in README's table)."""
    from hp_hr.variants import base_of
    jobs, _ = protocol_jobs("small", None, ())
    done = {job: done_status(job, root) == (True, "") for job in jobs}
    complete: dict[tuple[str, str], bool] = {}
    for job, ok in done.items():
        key = (job.task, job.method)
        complete[key] = complete.get(key, True) and ok
    keep = [job for job, ok in done.items() if ok and (partial or (
        complete[(job.task, job.method)] and complete.get((job.task, base_of(job.algo)), False)))]
    return [job.folder(root) for job in keep]


def audited_runs(folders: list[Path]) -> list[Path]:
    """Seed 0 of each primary pair's H-variant (no tag) where it kept an audit trail."""
    pairs, _ = protocol_jobs("small", None, (), columns="pairs")
    wanted = {job.folder(BUNDLE) for job in pairs if job.algo.startswith("h-") and job.seed == 0}
    return [f for f in folders if f in wanted and (f / "audit.jsonl").exists()]


def bundle_files(partial: bool = False) -> list[Path]:
    folders = finished_runs(partial=partial)
    files = [f / name for f in folders for name in RUN_FILES]
    return files + [f / "audit.jsonl" for f in audited_runs(folders)]


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    p.add_argument("--dry-run", action="store_true", help="list the runs it would bundle and stop")
    p.add_argument("--partial", action="store_true",
                   help="also methods with unfinished seeds (or an unfinished base); not for the committed bundle")
    a = p.parse_args(argv)
    files = bundle_files(a.partial)
    runs = sorted({f.parent.relative_to(BUNDLE) for f in files})
    print(f"{len(runs)} finished runs of --protocol small under {BUNDLE.relative_to(ROOT)}")
    if a.dry_run:
        for r in runs:
            print(f"  {r}")
        return 0
    with tempfile.TemporaryDirectory(prefix="bundle-") as tmp:
        copy = Path(tmp) / "small"
        for f in files:
            dest = copy / f.relative_to(BUNDLE)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dest)
        out = Path(tmp) / "report"
        report.build(copy, out)
        shutil.rmtree(BUNDLE / "report", ignore_errors=True)
        shutil.copytree(out, BUNDLE / "report")
    subprocess.run([sys.executable, str(ROOT / "tests" / "test_results.py"), "--write"], check=True, cwd=ROOT)
    subprocess.run(["git", "add", "-f", "--", *[str(f.relative_to(ROOT)) for f in files]], check=True, cwd=ROOT)
    subprocess.run(["git", "add", "-A", "--", "results/small/report", "README.md"], check=True, cwd=ROOT)
    print("staged: the run files, results/small/report and README.md's table; review and commit")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
