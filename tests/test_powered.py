"""The powered study (results/powered): its plan is computed, not typed, the grid runs exactly the
plan's seeds, and the plan was committed before any of the study's runs."""
from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from conftest import copy_committed_runs
from protocol import studies
from runkeeper.seeding import PAPER_SEEDS

REPO = Path(__file__).resolve().parents[1]
FOLDER = REPO / "results" / "powered"


def _plan_module():
    spec = importlib.util.spec_from_file_location("powered_plan", FOLDER / "plan.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_welch_power_matches_a_simulation():
    """The noncentral-t power of the plan against the rejection rate of welch_p on normal samples."""
    import numpy as np
    from protocol.stats import welch_p
    plan = _plan_module()
    rs = np.random.RandomState(0)
    n, delta, sb, sh, alpha = 12, 1.0, 1.0, 1.5, 0.05 / 3
    hits = sum(welch_p(rs.normal(delta, sb, n), rs.normal(0.0, sh, n)) < alpha for _ in range(4000))
    assert abs(hits / 4000 - plan.welch_power(delta, sb, sh, n, alpha)) < 0.025


def test_seeds_needed_is_the_least_n_with_the_power():
    plan = _plan_module()
    for r in plan.plan():
        args = (r["delta"], r["sd_base"], r["sd_h"])
        assert plan.welch_power(*args, r["n"], 0.05 / 3) >= 0.8 > plan.welch_power(*args, r["n"] - 1, 0.05 / 3)


def test_grid_runs_the_plans_numbers():
    plan = _plan_module()
    rows = plan.plan()
    assert [r["task"] for r in rows] == list(studies.POWERED_TASKS)
    for r in rows:
        pair, n = studies.POWERED_TASKS[r["task"]]
        assert "→".join(pair) == r["pair"] and n == r["n"]
        assert r["seeds"] == (studies.POWERED_SEED_START, studies.POWERED_SEED_START + n - 1)
    jobs, _ = studies.protocol_jobs("powered", None, ())
    assert len(jobs) == 2 * sum(r["n"] for r in rows)
    assert not {j.seed for j in jobs} & set(PAPER_SEEDS)
    for r in rows:          # the small study's flags: its budget, 21 evaluations, no early stop
        flags = {j.flags for j in jobs if j.task == r["task"]}
        assert flags == {studies.small_flags(r["task"], r["pair"].split("→")[0])}
        assert f"--total-steps {r['budget']}" in " ".join(flags.pop())
    # seed by seed: at any cut of the list the two arms differ by at most one run
    for k in range(len(jobs)):
        for task, (pair, _) in studies.POWERED_TASKS.items():
            counts = [sum(1 for j in jobs[:k] if j.task == task and j.algo == a) for a in pair]
            assert abs(counts[0] - counts[1]) <= 1


def test_plan_md_holds_the_computed_table():
    """The table in PLAN.md is the one plan.py computes now (numbers, not wording)."""
    plan = _plan_module()
    text = (FOLDER / "PLAN.md").read_text()
    for r in plan.plan():
        line = next(x for x in text.splitlines() if x.startswith(f"| {r['task']} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert float(cells[2]) == pytest.approx(r["threshold"], abs=5e-4)
        assert int(cells[3]) == r["budget"]
        assert int(cells[8]) == r["n"]
        assert float(cells[9]) == pytest.approx(r["power_at_n"], abs=5e-4)
        assert cells[11] == f"{r['seeds'][0]}-{r['seeds'][1]}"


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True).stdout.strip()


def _history_or_skip() -> None:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("no git checkout: the plan's order needs the history")
    if _git("rev-parse", "--is-shallow-repository") == "true":
        pytest.skip("a shallow clone: the plan's order needs the whole history")


def _first_commit(path: Path) -> str:
    out = _git("log", "--diff-filter=A", "--format=%H", "--", str(path.relative_to(REPO)))
    return out.splitlines()[-1] if out else ""


def _is_ancestor(a: str, b: str) -> bool:
    return subprocess.run(["git", "-C", str(REPO), "merge-base", "--is-ancestor", a, b]).returncode == 0


def test_plan_precedes_every_run():
    _history_or_skip()
    plan = _first_commit(FOLDER / "PLAN.md")
    assert plan, "PLAN.md is not committed"
    for summary in sorted(FOLDER.glob("*/*/seed*/summary.json")):
        added = _first_commit(summary)
        if not added:
            continue        # a run not committed yet is checked once it is
        assert added != plan and _is_ancestor(plan, added), f"{summary.parent} was committed before (or with) the plan"
        ran_from = json.loads((summary.parent / "config.json").read_text())["git_commit"]
        code = re.sub(r"\+dirty$", "", ran_from)
        assert _is_ancestor(plan, code), f"{summary.parent} ran from {ran_from}, which lacks the plan"


def _plan_numbers(text: str) -> tuple[list[str], set[str]]:
    """(the table's lines, every number written anywhere) of a PLAN.md text."""
    return [ln for ln in text.splitlines() if ln.startswith("|")], set(re.findall(r"\d+(?:[.,]\d+)*", text))


def test_later_edits_of_the_plan_change_its_wording_only():
    """Every version of PLAN.md after the one that set the plan has the same table and writes no
    number that the plan did not: a reworded sentence passes, a changed seed count or mark fails."""
    _history_or_skip()
    versions = _git("log", "--format=%H", "--", "results/powered/PLAN.md").splitlines()
    first_table, first_numbers = _plan_numbers(_git("show", f"{versions[-1]}:results/powered/PLAN.md"))
    for text in [_git("show", f"{v}:results/powered/PLAN.md") for v in versions[:-1]] + [
            (FOLDER / "PLAN.md").read_text()]:
        table, numbers = _plan_numbers(text)
        assert table == first_table, "the plan's table changed after it was set"
        assert numbers <= first_numbers, f"numbers the plan did not write: {sorted(numbers - first_numbers)}"
    edited = (FOLDER / "PLAN.md").read_text().replace("17 | 0.824", "18 | 0.824")
    assert _plan_numbers(edited)[0] != first_table                   # the check bites on a changed seed count


def test_the_committed_report_rebuilds_byte_for_byte(tmp_path):
    """results/powered/report is what analyse.py makes of the committed runs, to the byte."""
    committed = FOLDER / "report"
    if not committed.is_dir():
        pytest.skip("no report committed yet")
    spec = importlib.util.spec_from_file_location("powered_analyse", FOLDER / "analyse.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    runs = tmp_path / "runs"
    copy_committed_runs(FOLDER, runs)
    assert mod.main(["--runs", str(runs), "--out", str(tmp_path / "report")]) == 0
    for f in sorted(committed.iterdir()):
        assert (tmp_path / "report" / f.name).read_bytes() == f.read_bytes(), f"{f.name} differs"
