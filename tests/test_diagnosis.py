"""results/diagnosis/analyse.py, the script behind docs/results.md: its readings of a run; and every
figure README.md and docs/*.md quote, recomputed from the committed run folders and report tables.

A quoted figure carries a marker right after it, ``0.027<!-- SOURCE: ARG, ARG -->``, where SOURCE is a
CSV file of the repository (ARGS: the leading cells of its row, then the column) or a name in
``SOURCES`` (ARGS: that function's arguments), and the figure must be the source's value written
with the figure's own decimals (k and M after it scale by 1e3 and 1e6; < or > before it makes it a
bound), so rewording the sentence around a figure changes nothing and a stale figure fails."""
from __future__ import annotations

import functools
import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "results" / "diagnosis" / "analyse.py"

pytestmark = pytest.mark.skipif(not SCRIPT.exists(), reason="no diagnosis committed")


@pytest.fixture(scope="module")
def analyse():
    spec = importlib.util.spec_from_file_location("analyse", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(returns, every=10):
    from protocol import endpoints as ep
    steps = np.arange(len(returns), dtype=float) * every
    return ep.RunRecord(path=Path("."), task="t", method="m", algo="m", tag="", seed=0, steps=steps,
                        returns=np.asarray(returns, dtype=float), summary={"budget": int(steps[-1])})


def test_held_is_the_first_evaluation_after_the_last_one_below_the_mark(analyse):
    assert analyse.steps_held(_run([0, 5, 1, 6, 7]), 4.0) == 30.0      # crossed at 10, fell, held from 30
    assert analyse.steps_held(_run([5, 6, 7]), 4.0) == 0.0               # never below
    assert analyse.steps_held(_run([0, 5, 6, 1]), 4.0) == 30.0           # ends below: the budget
    assert analyse.steps_held(_run([0, 4, 4]), 4.0) == 10.0              # at the mark counts as held


def test_a_study_takes_each_method_from_the_first_folder_that_has_it(analyse, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    (b / "T" / "ppo").mkdir(parents=True)
    (a / "T" / "h-ppo").mkdir(parents=True)
    (b / "T" / "h-ppo").mkdir(parents=True)
    assert analyse.method_folder((a, b), "T", "ppo") == b / "T" / "ppo"
    assert analyse.method_folder((a, b), "T", "h-ppo") == a / "T" / "h-ppo"
    assert analyse.method_folder((a, b), "T", "dqn") == a / "T" / "dqn"
    assert analyse.method_folder(b, "T", "ppo") == b / "T" / "ppo"


def test_the_subgoal_push_reads_the_decisions_that_reached_a_subgoal(analyse, tmp_path, monkeypatch):
    import json
    from types import SimpleNamespace
    run = tmp_path / "T" / "h-x" / "seed0"
    run.mkdir(parents=True)
    recs = [{"kind": "header"},
            {"kind": "decision", "step": 8, "p_base": 0.2, "p_prior": 0.3},      # reaches the key
            {"kind": "reward", "step": 8, "increments": {"has_key": 0.165, "progress": 0.01}},
            {"kind": "decision", "step": 88, "p_base": 0.5, "p_prior": 0.4},     # progress only
            {"kind": "reward", "step": 88, "increments": {"has_key": 0.0, "progress": 0.02}},
            {"kind": "decision", "step": 168, "p_base": 0.1, "p_prior": 0.1},    # no reward record
            {"kind": "decision", "step": 248, "p_base": 0.4, "p_prior": 0.4},    # loses the key
            {"kind": "reward", "step": 248, "increments": {"has_key": -0.17, "progress": 0.0}}]
    (run / "audit.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    monkeypatch.setattr(analyse, "HERE", tmp_path)
    monkeypatch.setitem(analyse.STUDIES, "t", (tmp_path, "T", "x", ("h-x",)))
    monkeypatch.setitem(analyse.SUBGOALS, "t", ("has_key",))
    monkeypatch.setattr(analyse, "runs", lambda root, task, m: [SimpleNamespace(path=run, seed=0)] if m == "h-x" else [])
    (tmp_path / "t").mkdir()
    got = analyse.subgoal_push("t")
    assert list(got) == ["h-x"] and got["h-x"][0] == 1
    assert got["h-x"][1:] == pytest.approx((1.5, (0.8 + 1.0) / 2))    # the key pick-up; the other two
    (run / "audit.jsonl").unlink()                      # the cache alone gives the same figures
    assert analyse.subgoal_push("t")["h-x"] == pytest.approx(got["h-x"])


# --------------------------------------------------------------------------------------------
# Figures quoted in README.md and docs/*.md, each checked against the source its marker names
# --------------------------------------------------------------------------------------------

PAGES = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
_NUMBER = r"(?P<bound>[<>]=?\s?|≥\s?|≤\s?)?(?P<num>[-−]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?)(?P<unit>[kM%]?)"
MARKER = re.compile(r"(?:" + _NUMBER + r")?(?P<gap>\s*)<!--\s*(?P<source>[^:>]+?):(?P<args>[^>]*?)-->")
HERE_DIAG = ROOT / "results" / "diagnosis"


def markers(text: str):
    """(line, the figure or None, its bound or '', its unit, the source, its arguments) of every marker."""
    for m in MARKER.finditer(text):
        num = m.group("num") if m.group("num") and not m.group("gap") else None
        yield (text.count("\n", 0, m.start()) + 1, num, (m.group("bound") or "").strip(), m.group("unit") or "",
               m.group("source").strip(), [a.strip() for a in m.group("args").split(",")] if m.group("args").strip() else [])


def _all_markers():
    for page in PAGES:
        for line, num, bound, unit, source, args in markers(page.read_text()):
            if " " in source:
                continue                                # a comment, e.g. the table markers of test_results.py
            yield pytest.param(page, line, num, bound, unit, source, args, id=f"{page.name}:{line}")


_analyse_mod = None


def _analyse():
    global _analyse_mod
    if _analyse_mod is None:
        spec = importlib.util.spec_from_file_location("analyse_for_figures", SCRIPT)
        _analyse_mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(_analyse_mod)
    return _analyse_mod


@functools.lru_cache(maxsize=None)
def _summary(study: str):
    thr, rows = _analyse().summarise(study, write=False)
    assert thr is not None, f"{study}: no finished base runs committed"
    return thr, {r["method"]: r for r in rows}


def _diagnosis(study, method, field):
    """python results/diagnosis/analyse.py STUDY: a field of METHOD's row (kl0..kl2: the KL phases;
    below: seeds that end under the mark; sooner/later: % of the base's median steps to the mark;
    threshold, s0, plateau: the study's mark)."""
    thr, rows = _summary(study)
    if field in ("threshold", "s0", "plateau"):
        return {"threshold": thr.value, "s0": thr.s0, "plateau": thr.plateau}[field]
    row = rows[method]
    assert row["n"] > 0, f"{study}: no finished {method} runs committed"
    if field.startswith("kl"):
        return row["kl"][int(field[2:])]
    if field == "below":
        return row["n"] - row["ends_above"]
    if field in ("sooner", "later"):
        base = rows[_analyse().STUDIES[study][2]]["steps80"]
        pct = 100 * (base - row["steps80"]) / base
        return pct if field == "sooner" else -pct
    return row[field]


def _diffs(study, a, b):
    """analyse.py STUDY: METHOD A's mean final score minus METHOD B's."""
    _, rows = _summary(study)
    return rows[a]["final"] - rows[b]["final"]


def _untimed(what):
    """The study's runs whose summary.json has no cpu_s (results/small/report/per_run.csv): their
    count, or their wall-clock in hours."""
    import csv
    rows = [r for r in csv.DictReader((ROOT / "results" / "small" / "report" / "per_run.csv").open()) if not r["cpu_s"]]
    return len(rows) if what == "count" else sum(float(r["wall_s"]) for r in rows) / 3600


def _seeds(study, method, what, stat):
    """Over METHOD's seeds in STUDY: the min, max or median of the final score or the steps to the mark."""
    from protocol import endpoints as ep
    a = _analyse()
    thr, _ = _summary(study)
    roots, task, _, _ = a.STUDIES[study]
    rs = a.runs(roots, task, method)
    if what == "final":
        x = np.array([ep.final_score(r.returns) for r in rs])
    else:
        x = np.array([ep.steps_to_threshold(r.steps, r.returns, thr.value, r.budget)[0] for r in rs])
    return float({"min": np.min, "max": np.max, "median": np.median}[stat](x))


def _never(study, method, k):
    """The k-th (from 0) seed of METHOD in STUDY that scores 0 at every evaluation."""
    a = _analyse()
    roots, task, _, _ = a.STUDIES[study]
    return sorted(r.seed for r in a.runs(roots, task, method) if not r.returns.any())[int(k)]


def _subgoal(study, what):
    """analyse.py STUDY's push on the acts that reach a subgoal: n decisions, their ratio pi'/pi, the
    ratio elsewhere, or the ratio as per cent more likely."""
    a = _analyse()
    n, at, other = a.subgoal_push(study, write=False)[a.STUDIES[study][3][0]]
    return {"n": n, "ratio": at, "other": other, "pct": 100 * (at - 1)}[what]


def _shaping(study):
    """analyse.py STUDY's shaping scale: mean |lambda dPhi| / mean |r| over seed 0's audited steps."""
    a = _analyse()
    roots, task, _, methods = a.STUDIES[study]
    got = a.shaping_scale(roots, task, methods[0])
    assert got is not None, f"{study}: seed 0's audit.jsonl of {methods[0]} is not committed"
    return got[0]


@functools.lru_cache(maxsize=None)
def _trends(study):
    return _analyse().grid_trend(study)


def _trend(study, axis, what=None):
    """analyse.py STUDY's trend along AXIS (beta0, lam): n, rho_steps, p_steps, rho_final, p_final;
    or holm_min, the smallest Holm-adjusted p of all the trend tests."""
    from protocol import stats as st
    t = _trends(study)
    if axis == "holm_min":
        return min(st.holm([v for ax in t.values() for v in (ax[3], ax[5])]))
    n, _, rho_s, p_s, rho_f, p_f = t[axis]
    return {"n": n, "rho_steps": rho_s, "p_steps": p_s, "rho_final": rho_f, "p_final": p_f}[what]


def _evals(run, stat, *xs):
    """One run's evals.csv (RUN: its folder): min, max, count; at STEP; mean A B (steps A..B);
    first_above X (the step of the first evaluation above X), before_first_above X (the one before it),
    last_above X, held_above X (the first step from which every evaluation is above X), count_above X."""
    import csv
    rows = list(csv.DictReader((ROOT / run / "evals.csv").open()))
    steps = np.array([int(r["step"]) for r in rows])
    v = np.array([float(r["return_mean"]) for r in rows])
    x = [float(s) for s in xs]
    if stat in ("min", "max"):
        return float(getattr(v, stat)())
    if stat == "count":
        return len(v)
    if stat == "at":
        return float(v[steps == int(x[0])][0])
    if stat == "mean":
        return float(v[(steps >= x[0]) & (steps <= x[1])].mean())
    above = np.flatnonzero(v > x[0])
    if stat == "count_above":
        return len(above)
    if stat == "first_above":
        return int(steps[above[0]])
    if stat == "before_first_above":
        return int(steps[above[0] - 1])
    if stat == "last_above":
        return int(steps[above[-1]])
    if stat == "held_above":
        return int(next(s for i, s in enumerate(steps) if (v[i:] > x[0]).all()))
    raise KeyError(stat)


def _network(run, column, stat=None):
    """results/diagnosis/doorkey-a2c/network.csv (python results/diagnosis/network.py): RUN's COLUMN,
    or with RUN = others the min or max of COLUMN over every run but H-A2C seed 123 (pct: x 100)."""
    import csv
    rows = {r["run"]: r for r in csv.DictReader((HERE_DIAG / "doorkey-a2c" / "network.csv").open())}
    if run != "others":
        return float(rows[run][column])
    x = [float(r[column]) for k, r in rows.items() if k != "h-a2c/seed123"]
    got = min(x) if stat.startswith("min") else max(x)
    return 100 * got if stat.endswith("pct") else got


def _cpu(study, method):
    """The median cpu_s of summary.json over METHOD's seeds in STUDY's folder."""
    import json
    a = _analyse()
    folder = a.method_folder(a.STUDIES[study][0], a.STUDIES[study][1], method)
    return float(np.median([json.loads((d / "summary.json").read_text())["cpu_s"] for d in folder.glob("seed*")]))


@functools.lru_cache(maxsize=None)
def _dry_run_line():
    import io
    import tempfile
    from contextlib import redirect_stdout
    from protocol import grid
    from test_results import committed_runs
    with tempfile.TemporaryDirectory() as tmp, redirect_stdout(io.StringIO()) as out:
        assert grid.main(["--protocol", "small", "--dry-run", "--out", str(committed_runs(Path(tmp)))]) == 0
    line = next(ln for ln in out.getvalue().splitlines() if ln.startswith("finished:"))
    return re.match(r"finished: (\d+) runs, ([\d.,]+) CPU-hours measured(?: \((\d+) of them record it\))?; "
                    r"to run: (\d+) runs, about ([\d.,]+) CPU-hours", line).groups()


def _dryrun(what):
    """python run.py --protocol small --dry-run --out results/small (on the committed runs): done, hours,
    recorded, todo, left."""
    got = dict(zip(("done", "hours", "recorded", "todo", "left"), _dry_run_line()))[what]
    return float(got.replace(",", ""))


@functools.lru_cache(maxsize=None)
def _danda_table(task):
    from scipy import stats
    from protocol import endpoints as ep
    here = ROOT / "results" / "danda"
    def runs(root, method):
        return [ep.load_run(d) for d in sorted((root / task / method).glob("seed*"))]
    base = runs(here / "td", "ppo")
    thr = ep.baseline_threshold(base)
    out = {}
    for name, rs in (("ppo", base), ("td", runs(here / "td", "h-ppo")), ("soft", runs(here / "soft", "h-ppo"))):
        out[name] = (np.array([ep.steps_to_threshold(r.steps, r.returns, thr.value, r.budget)[0] for r in rs]),
                     np.array([ep.final_score(r.returns) for r in rs]))
    return out, stats


def _danda(task, method, what, other=None):
    """python results/danda/analyse.py: METHOD (ppo, td, soft) on TASK: steps_median, steps_mean, final,
    final_sd; or p_steps / p_final, Welch's p of METHOD against OTHER."""
    cols, stats = _danda_table(task)
    s, f = cols[method]
    if what.startswith("p_"):
        k = 0 if what == "p_steps" else 1
        return float(stats.ttest_ind(cols[method][k], cols[other][k], equal_var=False).pvalue)
    return float({"steps_median": np.median(s), "steps_mean": np.mean(s), "final": f.mean(),
                  "final_sd": f.std(ddof=1)}[what])


def _curve(study, method, k):
    """analyse.py STUDY: METHOD's seed-mean evaluation K (from 0; -1 the last), or its step with K step."""
    a = _analyse()
    roots, task, _, _ = a.STUDIES[study]
    rs = a.runs(roots, task, method)
    if str(k).endswith("step"):
        return float(rs[0].steps[int(str(k)[:-4])])
    return float(np.mean([r.returns[int(k)] for r in rs]))


def _landers(study, method, what):
    """Over METHOD's seeds in STUDY that end at or above the mark: the median first crossing (steps)
    or the median first evaluation from which the seed holds the mark (held)."""
    from protocol import endpoints as ep
    a = _analyse()
    thr, _ = _summary(study)
    roots, task, _, _ = a.STUDIES[study]
    rs = [r for r in a.runs(roots, task, method) if ep.final_score(r.returns) >= thr.value]
    if what == "held":
        return float(np.median([a.steps_held(r, thr.value) for r in rs]))
    return float(np.median([ep.steps_to_threshold(r.steps, r.returns, thr.value, r.budget)[0] for r in rs]))


def _fallers(study, method, k):
    """The k-th (from 0) earliest first crossing among METHOD's seeds in STUDY that end below the mark."""
    from protocol import endpoints as ep
    a = _analyse()
    thr, _ = _summary(study)
    roots, task, _, _ = a.STUDIES[study]
    got = sorted(ep.steps_to_threshold(r.steps, r.returns, thr.value, r.budget)[0]
                 for r in a.runs(roots, task, method) if ep.final_score(r.returns) < thr.value)
    return got[int(k)]


def _held_late(study, method, step):
    """How many of METHOD's seeds in STUDY hold the mark only from STEP or later (or never)."""
    a = _analyse()
    thr, _ = _summary(study)
    roots, task, _, _ = a.STUDIES[study]
    return sum(a.steps_held(r, thr.value) >= float(step) for r in a.runs(roots, task, method))


def _cpu_hours(study):
    """The CPU-hours (summary.json's cpu_s) of every run in STUDY's folder."""
    import json
    return sum(json.loads(f.read_text())["cpu_s"] for f in (HERE_DIAG / study).glob("*/*/seed*/summary.json")) / 3600


def _summary_json(run, field):
    """A run's summary.json (RUN: its folder): one field."""
    import json
    return json.loads((ROOT / run / "summary.json").read_text())[field]


@functools.lru_cache(maxsize=None)
def _paper_dry_run():
    import io
    import tempfile
    from contextlib import redirect_stdout
    from protocol import grid
    with tempfile.TemporaryDirectory() as tmp, redirect_stdout(io.StringIO()) as out:
        assert grid.main(["--protocol", "paper", "--dry-run", "--out", tmp]) == 0
    return out.getvalue()


def _paperdry(what, cores=None):
    """python run.py --protocol paper --dry-run (protocol/speeds.json): total CPU-hours, runs, longest
    (hours), or cores N (the least wall-clock hours on N cores)."""
    text = _paper_dry_run()
    total, runs, longest = re.search(r"estimated CPU time: ([\d.,]+) CPU-hours for (\d+) runs \(longest run ([\d.]+) h\)",
                                     text).groups()
    if what == "cores":
        return float(re.search(rf"on +{int(cores)} cores .*: at least ([\d.,]+) h", text).group(1).replace(",", ""))
    return float({"total": total, "runs": runs, "longest": longest}[what].replace(",", ""))


def _csv(path, args):
    """A CSV file of the repository: the row whose leading cells are ARGS[:-1], its column ARGS[-1]."""
    import csv
    *keys, column = args
    rows = [r for r in csv.DictReader((ROOT / path).open())
            if [r[c] for c in list(r)[:len(keys)]] == keys]
    assert len(rows) == 1, f"{path}: {len(rows)} rows start with {keys}"
    return float(rows[0][column])


SOURCES = {"diagnosis": _diagnosis, "diffs": _diffs, "untimed": _untimed, "seeds": _seeds, "curve": _curve,
           "landers": _landers, "fallers": _fallers, "held_late": _held_late, "cpu_hours": _cpu_hours,
           "summary": _summary_json, "paperdry": _paperdry, "never": _never, "subgoal": _subgoal, "shaping": _shaping,
           "trend": _trend, "evals": _evals, "network": _network, "cpu": _cpu, "dryrun": _dryrun, "danda": _danda}


def source_value(source: str, args: list[str]) -> float:
    if source.endswith(".csv"):
        return _csv(source, args)
    assert source in SOURCES, f"unknown source {source!r}: a CSV path or one of {sorted(SOURCES)}"
    return float(SOURCES[source](*args))


def figure_matches(num: str, bound: str, unit: str, value: float) -> bool:
    """The figure as written is the value at the figure's own decimals (unit k: thousands, M: millions),
    or, after a < or >, is bounded by it."""
    value = value / {"k": 1e3, "M": 1e6}.get(unit, 1.0)
    num = num.replace(",", "").replace("−", "-")
    if bound:
        written = float(num)
        return {"<": value < written, "<=": value <= written, "≤": value <= written,
                ">": value > written, ">=": value >= written, "≥": value >= written}[bound]
    decimals = len(num.split(".")[1]) if "." in num else 0
    def plain(s: str) -> str:                                  # -0.00 is 0.00
        return s[1:] if s.startswith("-") and not s.strip("-0.") else s
    return plain(f"{value:.{decimals}f}") == plain(num)


@pytest.mark.parametrize("page,line,num,bound,unit,source,args", list(_all_markers()))
def test_every_quoted_figure_is_its_source_s_value(page, line, num, bound, unit, source, args):
    where = f"{page.relative_to(ROOT)}:{line}"
    assert num is not None, f"{where}: the marker <!-- {source}: ... --> must follow its figure directly"
    value = source_value(source, args)
    assert figure_matches(num, bound, unit, value), (
        f"{where}: says {bound}{num}{unit}, but {source} {', '.join(args)} gives {value!r}")


def test_the_figure_markers_bite():
    """A changed figure fails, a reworded sentence around it does not, and a marker without a figure is found."""
    src = ("results/small/report/table_tests.csv", ["primary", "MiniGrid-DoorKey-5x5", "a2c→h-a2c", "adj p steps"])
    value = source_value(*src)
    ok, off = f"{value:.3f}", f"{value + 0.002:.3f}"
    for text, good in ((f"p = {ok}<!-- {src[0]}: {', '.join(src[1])} -->", True),
                       (f"after Holm it is only {ok}<!-- {src[0]}: {', '.join(src[1])} --> now", True),
                       (f"p = {off}<!-- {src[0]}: {', '.join(src[1])} -->", False)):
        [(_, num, bound, unit, source, args)] = markers(text)
        assert figure_matches(num, bound, unit, source_value(source, args)) is good, text
    [(_, num, *_)] = markers("p is small <!-- diagnosis: a, b, c -->")
    assert num is None
    assert figure_matches("57.4", "", "k", 57426.0) and not figure_matches("57.5", "", "k", 57426.0)
    assert figure_matches("0.001", "<", "", 0.0004) and not figure_matches("0.001", "<", "", 0.002)
    assert figure_matches("2,541", "", "", 2541.2) and figure_matches("-0.5", "", "", -0.52)


# --------------------------------------------------------------------------------------------
# Claims the pages make about the data as a whole (no single figure to mark)
# --------------------------------------------------------------------------------------------

def test_every_a2c_and_hp_only_evaluation_of_the_150k_doorkey_probe_is_0(analyse):
    roots, task, _, _ = analyse.STUDIES["doorkey-a2c-150k"]
    for m in ("a2c", "h-a2c+hp-only"):
        got = analyse.runs(roots, task, m)
        assert got and all(len(r.returns) == 21 and not r.returns.any() for r in got), m


def test_the_dead_network_of_h_a2c_seed_123_answers_every_state_alike():
    import csv
    rows = {r["run"]: r for r in csv.DictReader((HERE_DIAG / "doorkey-a2c" / "network.csv").open())}
    dead = rows.pop("h-a2c/seed123")
    assert float(dead["conv_off"]) == 1.0 and float(dead["value_sd"]) == 0.0 and dead["greedy"] == "0 0 0 1600 0 0 0"
    assert len(rows) == 9 and all(r["collapse_step"] == "nan" for r in rows.values())


def test_seeds_13_and_21_of_a2c_change_their_outcome_with_the_cpu(analyse):
    roots = {"AVX2": ROOT / "results" / "small", "AVX-512": HERE_DIAG / "doorkey-a2c-avx512"}
    def returns(root, seed):
        return next(r for r in analyse.runs(root, "MiniGrid-DoorKey-5x5", "a2c") if r.seed == seed).returns
    assert returns(roots["AVX2"], 13).any() and not returns(roots["AVX-512"], 13).any()
    assert not returns(roots["AVX2"], 21).any() and returns(roots["AVX-512"], 21).max() > 0.9
    assert returns(roots["AVX-512"], 123).max() > 0.9              # A2C's seed 123 learns on AVX-512


def test_sokoban_s_widest_difference_of_means_is_h_ppo_against_hp_only(analyse):
    _, rows = analyse.summarise("sokoban-ppo", write=False)
    r = {row["method"]: row for row in rows}
    widest = max(abs(r[a]["final"] - r[b]["final"]) for a in r for b in r)
    assert widest == pytest.approx(r["h-ppo"]["final"] - r["h-ppo+hp-only"]["final"])
    assert 1.5 < np.mean([r[m]["final_sd"] for m in r]) / widest < 2.5      # "about twice"


def test_no_lunarlander_grid_setting_differs_from_ppo_at_5_percent(analyse):
    _, rows = analyse.summarise("lunarlander-grids", write=False)
    h = [r for r in rows if r["method"] != "ppo"]
    assert len(h) == 13
    assert min(r["steps80"] for r in h) == next(r["steps80"] for r in h if r["method"] == "h-ppo+beta1")
    assert max(r["steps80"] for r in h) == next(r["steps80"] for r in h if r["method"] == "h-ppo+beta0.25")
    assert all(min(r["p_steps"], r["p_final"]) >= 0.05 for r in h)
    assert [r["method"] for r in h if r["held"] >= 500_000] == ["h-ppo+drop-bheda"]
    t = analyse.grid_trend("lunarlander-grids")
    assert min(v for ax in t.values() for v in (ax[3], ax[5])) == t["lam"][5]   # the lambda-final trend


NETWORK = ROOT / "results" / "diagnosis" / "network.py"


@pytest.fixture(scope="module")
def network():
    spec = importlib.util.spec_from_file_location("network", NETWORK)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _doorkey_agent():
    import torch
    from predicates import registry
    from runkeeper.networks import ActorCritic
    from gymnasium import spaces
    task = registry.get_task("MiniGrid-DoorKey-5x5")
    torch.manual_seed(0)
    agent = ActorCritic(spaces.Box(0, 255, (40, 40, 3), np.uint8), spaces.Discrete(7), task.network)
    obs = torch.as_tensor(np.random.default_rng(0).integers(0, 256, (64, 40, 40, 3)), dtype=torch.uint8)
    return agent, obs


def test_a_network_whose_conv_features_never_fire_answers_every_state_alike(network):
    """network.health: a fresh network depends on its input; one whose last conv layer is pushed below
    0 everywhere (every feature off, as H-A2C seed 123's) gives one value and one set of logits."""
    import torch
    agent, obs = _doorkey_agent()
    alive = network.health(agent, obs)
    assert alive["conv_off"] < 0.9 and alive["value_sd"] > 1e-3 and alive["logits_sd"] > 1e-4
    with torch.no_grad():
        agent.body.conv[4].bias.fill_(-1e3)
    dead = network.health(agent, obs)
    assert dead["conv_off"] == 1.0 and dead["value_sd"] == 0.0 and dead["logits_sd"] == 0.0
    assert sorted(dead["greedy"])[-1] == len(obs)                       # one action for every state


def test_a_collapse_is_the_first_window_below_half_the_best_after_it(network):
    step = np.arange(0, 200_000, 1000, dtype=float)
    ret = np.where(step < 50_000, 0.1, np.where(step < 110_000, 0.9, np.where(step < 120_000, 0.5, 0.2)))
    ent, ev, kl = np.full_like(step, 1.5), np.full_like(step, 0.9), np.full_like(step, 0.005)
    got = network.collapse(step, ret, ent, ev, kl)
    assert got["collapse_step"] == 120_000 and got["best"] == pytest.approx(0.9)
    # "before" ends a window early: the window just before the collapse already falls (0.5)
    assert got["ret_before"] == pytest.approx(0.9) and got["ret_after"] == pytest.approx(0.2)
    steady = network.collapse(step, np.where(step < 50_000, 0.1, 0.9), ent, ev, kl)
    assert np.isnan(steady["collapse_step"]) and np.isnan(steady["ret_after"])


def test_the_grid_trend_ranks_the_runs_of_one_axis_against_its_values(analyse, monkeypatch):
    """grid_trend takes the runs that differ from the full H-variant in one axis only: a dropped
    component, the other axis moved, or a grid value repeating the default (lam0.5 = h-ppo) are
    left out, and Spearman's rho of an ordered toy grid is exactly -1 (steps) and +1 (final)."""
    from types import SimpleNamespace

    def run(beta0, lam, cross_at, final, drop="", seed=0):
        returns = [0.0] * cross_at + [10.0 + final] * (8 - cross_at)
        r = _run(returns)
        r.seed = seed
        r.config = {"args": {"beta0": beta0, "lam": lam, "drop": drop}}
        return r

    by_method = {"h-x": [run(0.6, 0.5, 3, 2.0)], "h-x+beta0.25": [run(0.25, 0.5, 5, 0.0)],
                 "h-x+beta1": [run(1.0, 0.5, 1, 4.0)], "h-x+lam0.5": [run(0.6, 0.5, 7, -9.0)],   # repeats h-x
                 "h-x+lam1": [run(0.6, 1.0, 2, 0.0)], "h-x+drop-sama": [run(0.6, 0.5, 7, -9.0, "sama", seed=1)],
                 "h-x+beta0.5": [run(0.5, 1.0, 7, -9.0)]}                                   # lam moved too
    monkeypatch.setitem(analyse.STUDIES, "t", (Path("."), "T", "x", tuple(by_method)))
    monkeypatch.setattr(analyse, "runs", lambda root, task, m: by_method.get(m, []))
    monkeypatch.setattr(analyse, "summarise", lambda name, write=True: (SimpleNamespace(value=5.0), []))
    got = analyse.grid_trend("t")
    assert list(got) == ["beta0"]                         # lam has two values only (0.5, 1): left out
    n, k, rho_steps, _, rho_final, _ = got["beta0"]
    assert (n, k) == (3, 3) and rho_steps == pytest.approx(-1.0) and rho_final == pytest.approx(1.0)
