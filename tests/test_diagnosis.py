"""results/diagnosis/analyse.py, the script behind README "Results" / "Why, measured": its readings
of a run, and the figures the README quotes, recomputed from the committed run folders."""
from __future__ import annotations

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


def _readme() -> str:
    return re.sub(r"\s+", " ", (ROOT / "README.md").read_text())


#: (study, method, what the README says, built from that method's row)
QUOTES = [
    ("cartpole-ppo", "ppo", lambda r: f"PPO ends at {r['final']:.0f} ± {r['final_sd']:.0f}"),
    ("cartpole-ppo", "h-ppo", lambda r: f"H-PPO at {r['final']:.0f} ± {r['final_sd']:.0f}"),
    ("cartpole-ppo", "h-ppo", lambda r: f"Welch p = {r['p_final']:.2f}"),
    ("cartpole-ppo", "h-ppo+hp-only", lambda r: f"{r['final']:.0f} ± {r['final_sd']:.0f} with HP only"),
    ("cartpole-ppo", "h-ppo+hr-only", lambda r: f"{r['final']:.0f} ± {r['final_sd']:.0f} with HR only"),
    ("cartpole-ppo", "h-ppo+hr-only", lambda r: f"falls from {r['before']:.0f} to {r['after']:.0f}"),
    ("cartpole-ppo", "h-ppo", lambda r: f"{r['kl'][0]:.4f} nats on H-PPO CartPole"),
    ("cartpole-dqn", "h-dqn+hp-only", lambda r: f"H-DQN ends at {r['final']:.0f} ± {r['final_sd']:.0f}"),
    ("cartpole-dqn", "dqn", lambda r: f"DQN ends at {r['final']:.0f} ± {r['final_sd']:.0f}"),
    ("cartpole-dqn", "h-dqn+hp-only", lambda r: f"(Welch p = {r['p_final']:.2f}"),
    ("cartpole-dqn", "h-dqn", lambda r: f"With the shaping on it ends at {r['final']:.0f} ± {r['final_sd']:.0f}"),
    ("doorkey-ppo", "h-ppo", lambda r: f"{r['kl'][0]:.4f} falling to {r['kl'][2]:.4f} on DoorKey"),
    ("doorkey-ppo", "pbrs-ppo", lambda r: f"reaches PPO's mark at a median of {r['steps80']:.0f} steps"),
    ("doorkey-ppo", "ppo", lambda r: f"against PPO's {r['steps80']:.0f}"),
    ("doorkey-ppo", "h-ppo", lambda r: f"and H-PPO's {r['steps80']:.0f}: 11.0% sooner"),
    ("doorkey-ppo", "pbrs-ppo", lambda r: f"It ends at {r['final']:.3f} ± {r['final_sd']:.3f}"),
    ("doorkey-ppo", "ppo", lambda r: f"PPO at {r['final']:.3f} ± {r['final_sd']:.3f}"),
    ("doorkey-a2c-150k", "h-a2c", lambda r: f"H-A2C: {r['crossed']} of {r['n']} seeds cross the mark by 150k, at a "
                                            f"median of {r['steps80']:.0f} steps"),
    ("doorkey-a2c-150k", "h-a2c+hr-only", lambda r: f"{r['crossed']} of {r['n']} cross it (Fisher's exact p = "
                                                    f"{r['p_hit_vs_full']:.3f} against H-A2C), the first at "
                                                    f"{r['earliest']:.0f} steps"),
    ("doorkey-a2c-150k", "h-a2c+hp-only", lambda r: f"HP only (`h-a2c --lam 0`): {r['crossed']} of {r['n']}, with "
                                                    f"every evaluation of every seed at 0 (p = {r['p_hit_vs_full']:.3f})"),
    ("doorkey-a2c-150k", "h-a2c", lambda r: f"KL(pi' || pi_theta) is {r['kl'][0]:.4f} nats"),
    ("doorkey-a2c-150k", "h-a2c", lambda r: f"H-A2C's at {r['earliest']:.0f})"),
    ("doorkey-a2c", "a2c", lambda r: f"A2C's {r['n']} seeds reach the pair's mark at a median of {r['steps80']:.0f} steps"),
    ("doorkey-a2c", "a2c", lambda r: f"and {r['ends_above']} of them end above it"),
    ("doorkey-a2c", "h-a2c", lambda r: f"at a median of {r['steps80']:.0f} steps, all "
                                       f"{'ten' if r['crossed'] == r['n'] == 10 else r['crossed']} of them, the first "
                                       f"at {r['earliest']:.0f}"),
    ("doorkey-a2c", "a2c", lambda r: f"A2C's reach it at {r['steps80']:.0f}"),
    ("doorkey-a2c", "h-a2c", lambda r: f"mean evaluation is {r['early']:.3f} and A2C's"),
    ("doorkey-a2c", "a2c", lambda r: f"and A2C's {r['early']:.3f}"),
    ("doorkey-a2c", "h-a2c", lambda r: "(Welch p < 0.001)" if r["p_early"] < 0.001 else f"(Welch p = {r['p_early']:.3f})"),
    ("doorkey-a2c", "h-a2c", lambda r: f"KL(pi' || pi_theta) is {r['kl'][0]:.4f} nats per decision before 1/3 of "
                                       f"the budget, {r['kl'][1]:.4f} up to the anneal and {r['kl'][2]:.4f} during it"),
    ("doorkey-a2c", "h-a2c", lambda r: f"close to the {r['kl'][1]:.4f} that the ten seeds average"),
    ("doorkey-a2c", "h-a2c", lambda r: f"H-A2C's final score ({r['final']:.3f} ± {r['final_sd']:.3f})"),
    ("doorkey-a2c", "a2c", lambda r: f"above A2C's ({r['final']:.3f} ± {r['final_sd']:.3f})"),
    ("doorkey-a2c-avx512", "a2c", lambda r: f"reach the mark at a median of {r['steps80']:.0f} steps ({r['crossed']} of "
                                            f"{r['n']} cross it)"),
    ("doorkey-a2c-avx512", "a2c", lambda r: f"and end at {r['final']:.3f} ± {r['final_sd']:.3f}. H-A2C's"),
    ("doorkey-a2c-avx512", "h-a2c", lambda r: f"(Welch p = {r['p_steps']:.3f} on the steps)"),
    ("doorkey-ppo", "h-ppo+hp-only", lambda r: f"reaches the mark at a median of {r['steps80']:.0f} steps"),
    ("doorkey-ppo", "h-ppo+hp-only", lambda r: f"and ends at {r['final']:.3f} ± {r['final_sd']:.3f}"),
    ("lunarlander-ppo", "h-ppo", lambda r: f"holds it at a median of {r['held']:.0f} steps"),
    ("lunarlander-ppo", "ppo", lambda r: f"and PPO at {r['held']:.0f}"),
    ("lunarlander-ppo", "h-ppo", lambda r: f"{r['ends_above']} H-PPO seeds"),
    ("lunarlander-ppo", "ppo", lambda r: f"and {r['ends_above']} PPO seeds end above the mark"),
    ("lunarlander-ppo", "h-ppo", lambda r: f"over 25k-100k steps is {r['early']:.0f}"),
    ("lunarlander-ppo", "ppo", lambda r: f"against PPO's {r['early']:.0f}"),
    ("lunarlander-ppo", "h-ppo", lambda r: f"(Welch p = {r['p_early']:.2f})"),
    ("lunarlander-ppo", "h-ppo", lambda r: f"{r['kl'][0]:.4f} nats per decision and falls to {r['kl'][2]:.4f}"),
    ("lunarlander-ppo", "h-ppo", lambda r: f"goes from {r['before']:.0f} at 50-65% of the budget to {r['after']:.0f}"),
    ("lunarlander-ppo", "h-ppo+hp-only", lambda r: f"HP only ends at {r['final']:.0f} ± {r['final_sd']:.0f} "
                                                   f"(Welch p = {r['p_final']:.2f}"),
    ("lunarlander-ppo", "h-ppo+hr-only", lambda r: f"HR only at {r['final']:.0f} ± {r['final_sd']:.0f} "
                                                   f"(p = {r['p_final']:.2f})"),
    ("lunarlander-ppo", "h-ppo+hr-only", lambda r: f"and HR only {r['n'] - r['ends_above']} of {r['n']}"),
    ("lunarlander-ppo", "h-ppo+hp-only", lambda r: f"HP only {r['n'] - r['ends_above']} of {r['n']}"),
    ("lunarlander-ppo", "pbrs-ppo", lambda r: f"ends at {r['final']:.0f} ± {r['final_sd']:.0f} (Welch p = "
                                              f"{r['p_final']:.2f} against PPO). {r['n'] - r['ends_above']} of its"),
    ("lunarlander-ppo", "pbrs-ppo", lambda r: f"holds the mark at a median of {r['held']:.0f} steps, against PPO's"),
    ("lunarlander-ppo", "ppo", lambda r: f"against PPO's {r['held']:.0f}. Holm"),
    ("lunarlander-ppo", "rnd-ppo", lambda r: f"reaches the mark at a median of {r['steps80']:.0f} steps"),
    ("lunarlander-ppo", "rnd-ppo", lambda r: f"(Welch p = {r['p_steps']:.3f}; 0.104 after Holm"),
    ("lunarlander-ppo", "rnd-ppo", lambda r: f"and ends at {r['final']:.0f} ± {r['final_sd']:.0f}."),
    ("pendulum-sac", "h-sac", lambda r: f"moves the SIR pick by {r['kl'][1]:.4f} nats per decision"),
    ("pendulum-sac", "h-sac", lambda r: f"and {r['kl'][2]:.4f} while beta anneals"),
    ("pendulum-sac", "h-sac", lambda r: f"{r['final']:.1f} ± {r['final_sd']:.1f} for H-SAC"),
    ("pendulum-sac", "sac", lambda r: f"{r['final']:.1f} ± {r['final_sd']:.1f} for SAC"),
    ("pendulum-sac", "h-sac", lambda r: f"(Welch p = {r['p_final']:.2f}). At"),
    ("sokoban-ppo", "h-ppo", lambda r: f"80% of PPO's gain from -5.93 to its plateau of -0.65) at a median of {r['steps80']:.0f} steps"),
    ("sokoban-ppo", "ppo", lambda r: f"and PPO's at {r['steps80']:.0f}: 4.4% sooner"),
    ("sokoban-ppo", "h-ppo", lambda r: f"All {'ten' if r['crossed'] == 10 else r['crossed']} H-PPO seeds cross the mark"),
    ("sokoban-ppo", "ppo", lambda r: f"and {r['crossed']} of PPO's."),
    ("sokoban-ppo", "h-ppo", lambda r: f"H-PPO ends at {r['final']:.2f} ± {r['final_sd']:.2f} against"),
    ("sokoban-ppo", "ppo", lambda r: f"against {r['final']:.2f} ± {r['final_sd']:.2f} (Welch p"),
    ("sokoban-ppo", "h-ppo", lambda r: f"(Welch p = {r['p_final']:.2f})"),
    ("sokoban-ppo", "h-ppo", lambda r: f"{r['kl'][0]:.4f} nats per decision before 1/3 of the budget, "
                                       f"{r['kl'][1]:.4f} up to the anneal and {r['kl'][2]:.4f} during it"),
    ("sokoban-ppo", "h-ppo", lambda r: f"goes from {r['before']:.2f} at 50-65% of the budget to {r['after']:.2f} at 85-100%"),
    ("sokoban-ppo", "ppo", lambda r: f"PPO's from {r['before']:.2f} to {r['after']:.2f}."),
    ("lunarlander-grids", "ppo", lambda r: f"PPO reaches it at a median of {r['steps80']:.0f} steps"),
    ("lunarlander-grids", "h-ppo", lambda r: f"H-PPO at {r['steps80']:.0f} (Welch p = {r['p_steps']:.2f})"),
    ("lunarlander-grids", "h-ppo+beta1", lambda r: f"range from {r['steps80']:.0f} steps (beta0 = 1)"),
    ("lunarlander-grids", "h-ppo+beta0.25", lambda r: f"to {r['steps80']:.0f} (beta0 = 0.25)"),
    ("lunarlander-grids", "h-ppo+beta0.25", lambda r: f"grows from {r['kl'][0]:.4f} nats per decision at beta0 = 0.25"),
    ("lunarlander-grids", "h-ppo+beta1", lambda r: f"to {r['kl'][0]:.4f} at beta0 = 1"),
    ("lunarlander-grids", "h-ppo+lam0.25", lambda r: f"ends at {r['final']:.0f} ± {r['final_sd']:.0f} with lambda = 0.25"),
    ("lunarlander-grids", "h-ppo+lam1", lambda r: f"at {r['final']:.0f} ± {r['final_sd']:.0f} with lambda = 1, where PPO"),
    ("lunarlander-grids", "h-ppo+lam1", lambda r: f"(Welch p = {r['p_final']:.2f}). Over the 20 runs"),
    ("lunarlander-grids", "ppo", lambda r: f"where PPO ends at {r['final']:.0f} ± {r['final_sd']:.0f}"),
    ("lunarlander-grids", "h-ppo+drop-bheda", lambda r: f"only {r['ends_above']} of the {r['n']} seeds end above the "
                                                        f"mark ({r['final']:.0f} ± {r['final_sd']:.0f})"),
    ("lunarlander-grids", "h-ppo+drop-bheda", lambda r: f"Its p against PPO is {r['p_final']:.2f}."),
    ("sokoban-ppo", "h-ppo+hp-only", lambda r: f"reaches the mark at a median of {r['steps80']:.0f} steps, 1.2% sooner"),
    ("sokoban-ppo", "h-ppo+hp-only", lambda r: f"with {r['crossed']} of {r['n']} seeds crossing it, and ends at "
                                               f"{r['final']:.2f} ± {r['final_sd']:.2f} (Welch p = {r['p_final']:.2f} "
                                               f"against PPO)"),
    ("sokoban-ppo", "pbrs-ppo", lambda r: f"reaches it at {r['steps80']:.0f} steps, 0.4% later, with all "
                                          f"{'ten' if r['crossed'] == r['n'] == 10 else r['crossed']} crossing"),
    ("sokoban-ppo", "pbrs-ppo", lambda r: f"ends at {r['final']:.2f} ± {r['final_sd']:.2f} (p = {r['p_final']:.2f})"),
]


@pytest.mark.parametrize("study,method,quote", QUOTES, ids=[f"{s}-{m}-{i}" for i, (s, m, _) in enumerate(QUOTES)])
def test_the_readme_quotes_what_analyse_computes_from_the_committed_runs(analyse, study, method, quote):
    thr, rows = analyse.summarise(study, write=False)
    assert thr is not None, f"{study}: no finished base runs committed"
    row = next(r for r in rows if r["method"] == method)
    assert row["n"] > 0, f"{study}: no finished {method} runs committed"
    text = quote(row)
    assert text in _readme(), (f"README no longer says {text!r} ({study}, {method}): run "
                               f"python results/diagnosis/analyse.py {study} and update README 'Results'")


def test_a2c_scores_0_at_every_evaluation_of_its_150k_doorkey_runs_as_the_readme_says(analyse):
    roots, task, _, _ = analyse.STUDIES["doorkey-a2c-150k"]
    seeds = {}
    for m in ("a2c", "h-a2c+hp-only"):                   # README: 0 at every evaluation, both
        got = analyse.runs(roots, task, m)
        assert got and all(len(r.returns) == 21 and not r.returns.any() for r in got), m
        seeds[m] = len(got)
    text = f"its {'ten' if seeds['a2c'] == 10 else seeds['a2c']} seeds' 150k runs score 0 at all 21 evaluations"
    assert text in _readme(), f"README no longer says {text!r}"


def test_the_quick_start_quotes_the_spread_of_h_a2c_s_final_scores(analyse):
    from protocol import endpoints as ep
    roots, task, _, _ = analyse.STUDIES["doorkey-a2c-150k"]
    final = np.array([ep.final_score(r.returns) for r in analyse.runs(roots, task, "h-a2c")])
    text = (f"H-A2C's final scores over the {len(final)} seeds run from {final.min():.2f} to {final.max():.2f} "
            f"with a median of {np.median(final):.2f}").replace("the 10 seeds", "the ten seeds")
    assert text in _readme(), f"README's quick start no longer says {text!r}"


@pytest.mark.parametrize("study,words", [
    ("doorkey-a2c-150k", "{pct}% more likely: pi'(a|s) / pi(a|s) = {at:.3f} over the {n} audited decisions after "
                         "which has_key or door_unlocked rose, and {other:.4f} over all the others"),
    ("doorkey-a2c", "{pct}% more likely (pi'/pi = {at:.3f} over the {n} audited decisions that did it)"),
    ("sokoban-ppo", "{pct}% more likely (pi'/pi = {at:.3f} over the {n} audited decisions after which "
                    "boxes_on_goals rose, and {other:.4f} over all the others)")])
def test_the_readme_quotes_the_prior_s_push_on_the_subgoal_acts(analyse, study, words):
    n, at_event, elsewhere = analyse.subgoal_push(study, write=False)[analyse.STUDIES[study][3][0]]
    text = words.format(pct=f"{100 * (at_event - 1):.1f}", at=at_event, n=n, other=elsewhere)
    assert text in _readme(), f"README no longer says {text!r}: python results/diagnosis/analyse.py {study}"


@pytest.mark.parametrize("study,text", [("lunarlander-ppo", "0.0025 of |r| per audited step"),
                                        ("doorkey-ppo", "on DoorKey it is 1.0409"),
                                        ("sokoban-ppo", "0.0451 of |r| per audited step")])
def test_the_readme_quotes_the_shaping_scale_of_the_committed_audit(analyse, study, text):
    roots, task, _, methods = analyse.STUDIES[study]
    got = analyse.shaping_scale(roots, task, methods[0])
    assert got is not None, f"{study}: seed 0's audit.jsonl of {methods[0]} is not committed"
    number = re.search(r"\d+\.\d+", text).group()
    assert f"{got[0]:.4f}" == number, f"{study}: the shaping scale is {got[0]:.4f}, README says {number}"
    assert text in _readme()


def test_the_readme_quotes_the_doorkey_a2c_budget_probe():
    """The run that set DoorKey-5x5's A2C budget (protocol/grid.py SMALL_TASKS): 0 up to 510k steps."""
    import csv
    path = ROOT / "results" / "diagnosis" / "doorkey-a2c-budget" / "MiniGrid-DoorKey-5x5" / "a2c" / "seed0" / "evals.csv"
    rows = [(int(r["step"]), float(r["return_mean"])) for r in csv.DictReader(path.open())]
    first = next(step for step, ret in rows if ret > 0)
    assert all(ret == 0 for step, ret in rows if step < first)
    after = dict(rows)
    text = (f"scored 0 up to {first - 30000} steps, then {after[first]:.2f} at {first} and "
            f"{after[first + 30000]:.2f} at {first + 30000}")
    assert text in _readme(), text


def _evals_at(folder: Path):
    import csv
    rows = list(csv.DictReader((folder / "evals.csv").open()))
    return np.array([int(r["step"]) for r in rows]), np.array([float(r["return_mean"]) for r in rows])


def _evals(*parts):
    import csv
    path = ROOT.joinpath("results", "diagnosis", *parts, "evals.csv")
    rows = list(csv.DictReader(path.open()))
    return np.array([int(r["step"]) for r in rows]), np.array([float(r["return_mean"]) for r in rows])


def test_the_readme_quotes_the_sokoban_budget_probes():
    """The runs that set Sokoban-7x7's budget (protocol/grid.py SMALL_TASKS): flat at 300k, PPO to 2M."""
    lows, highs = zip(*[(v.min(), v.max()) for _, v in
                        (_evals("sokoban-300k", "Sokoban-7x7", m, "seed0") for m in ("ppo", "a2c", "h-ppo"))])
    readme = _readme()
    assert f"evaluated between {min(lows):.2f} and {max(highs):.2f} at every" in readme
    steps, v = _evals("sokoban-budget", "Sokoban-7x7", "ppo", "seed0")
    held = next(int(s) for i, s in enumerate(steps) if (v[i:] > -5.5).all())
    assert f"stayed above -5.5 from {held} steps on" in readme
    means = [v[(steps >= a) & (steps <= b)].mean() for a, b in
             ((1_000_000, 1_300_000), (1_350_000, 1_650_000), (1_700_000, 2_000_000))]
    assert (f"was {means[0]:.2f} over 1.0-1.3M steps, {means[1]:.2f} over 1.35-1.65M and "
            f"{means[2]:.2f} over 1.7-2.0M") in readme


def test_the_readme_quotes_the_sokoban_a2c_probe():
    """A2C's seed 0 on Sokoban-7x7 run to 2M: flat at the no-box return (one evaluation above -5.5)."""
    steps, v = _evals("sokoban-budget", "Sokoban-7x7", "a2c", "seed0")
    above = steps[v > -5.5]
    readme = " ".join(_readme().split())              # line breaks as spaces
    assert len(above) == 1 and steps[-1] == 2_000_000
    assert (f"{len(v) - 1} of its {len(v)} evaluations were at or below -5.5 (the other, "
            f"{v[v > -5.5][0]:.2f}, at {above[0]} steps)") in readme
    means = [v[(steps >= a) & (steps <= b)].mean() for a, b in
             ((1_000_000, 1_300_000), (1_350_000, 1_650_000), (1_700_000, 2_000_000))]
    assert f"its means were {means[0]:.2f}, {means[1]:.2f} and {means[2]:.2f}" in readme


def test_the_readme_quotes_the_sokoban_h_a2c_probe_that_left_the_a2c_pair_out():
    """H-A2C's seed 0 on Sokoban-7x7 run to 2M: every evaluation at the no-box return (-6 to -5.75)."""
    steps, v = _evals("sokoban-budget", "Sokoban-7x7", "h-a2c", "seed0")
    readme = " ".join(_readme().split())
    assert steps[-1] == 2_000_000 and (v <= -5.5).all()
    assert f"all {len(v)} of its evaluations lay between {v.min():.2f} and {v.max():.2f}" in readme
    means = [v[(steps >= a) & (steps <= b)].mean() for a, b in
             ((1_000_000, 1_300_000), (1_350_000, 1_650_000), (1_700_000, 2_000_000))]
    assert f"with means of {means[0]:.2f}, {means[1]:.2f} and {means[2]:.2f}" in readme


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


def test_the_readme_quotes_the_dead_network_of_h_a2c_seed_123():
    import csv
    rows = {r["run"]: r for r in csv.DictReader((ROOT / "results" / "diagnosis" / "doorkey-a2c" / "network.csv").open())}
    dead = rows.pop("h-a2c/seed123")
    f = {k: float(v) for k, v in dead.items() if k not in ("run", "greedy")}
    assert f["conv_off"] == 1.0 and f["value_sd"] == 0.0 and dead["greedy"] == "0 0 0 1600 0 0 0"
    assert len(rows) == 9 and all(r["collapse_step"] == "nan" for r in rows.values())
    off = [float(r["conv_off"]) for r in rows.values()]
    sd = [float(r["value_sd"]) for r in rows.values()]
    for text in (f"at {f['collapse_step']:.0f} steps, the mean training return falls from {f['ret_before']:.3f} "
                 f"to {f['ret_after']:.3f}, the policy's entropy rises from {f['ent_before']:.3f} to {f['ent_after']:.3f}",
                 f"explained variance drops from {f['ev_before']:.3f} to {f['ev_after']:.3f}",
                 f"the logged KL was {f['kl_before']:.4f} nats per decision",
                 f"have {100 * min(off):.0f}–{100 * max(off):.0f}% of those features off and a value sd of "
                 f"{min(sd):.3f}–{max(sd):.3f}"):
        assert text in _readme(), f"README no longer says {text!r}: python results/diagnosis/network.py"


def test_the_readme_quotes_two_a2c_seeds_that_changed_their_outcome_with_the_cpu():
    """README "Long runs": A2C DoorKey seed 13 learns on the AVX2 machine (results/small) and not on the
    AVX-512 one (results/diagnosis/doorkey-a2c-avx512); seed 21 the other way round."""
    def returns(root, seed):
        steps, ret = _evals_at(root / "MiniGrid-DoorKey-5x5" / "a2c" / f"seed{seed}")
        return dict(zip(steps.tolist(), ret.tolist()))
    avx2, avx512 = ROOT / "results" / "small", ROOT / "results" / "diagnosis" / "doorkey-a2c-avx512"
    old13, new13, old21, new21 = returns(avx2, 13), returns(avx512, 13), returns(avx2, 21), returns(avx512, 21)
    first = min(k for k, v in old13.items() if v > 0)
    assert old13[first] >= 0.965 and all(v >= 0.965 for k, v in old13.items() if first <= k < 1_000_000)
    assert not any(new13.values()) and max(new13) == 1_000_000
    assert not any(old21.values()) and max(new21.values()) > 0.9
    last = max(k for k, v in old13.items() if v >= 0.965)
    text = (f"seed 13 scores {old13[first]:.2f} from {first} to {last} steps on the study's AVX2 machine and 0 at "
            f"every evaluation up to 1M steps on an AVX-512 one, and seed 21 does the reverse")
    assert text in _readme(), text


def test_the_readme_names_the_a2c_seeds_that_never_learn_on_each_machine(analyse):
    roots = {"AVX2": analyse.STUDIES["doorkey-a2c"][0], "AVX-512": analyse.STUDIES["doorkey-a2c-avx512"][0]}
    never = {}
    for cpu, root in roots.items():
        got = analyse.runs(root, "MiniGrid-DoorKey-5x5", "a2c")
        assert len(got) == 10, cpu
        never[cpu] = sorted(r.seed for r in got if not r.returns.any())
    text = (f"{never['AVX2'][0]} and {never['AVX2'][1]} on AVX2, {never['AVX-512'][0]} and {never['AVX-512'][1]} on AVX-512"
            if all(len(v) == 2 for v in never.values()) else repr(never))
    assert text in _readme(), text
    seed123 = next(r for r in analyse.runs(roots["AVX-512"], "MiniGrid-DoorKey-5x5", "a2c") if r.seed == 123)
    assert seed123.returns.max() > 0.9                  # "rerun on the machine that ran H-A2C it does"


def test_the_readme_quotes_the_cpu_time_of_a2c_on_each_machine(analyse):
    import json
    med = {}
    for cpu, study in (("AVX2", "doorkey-a2c"), ("AVX-512", "doorkey-a2c-avx512")):
        folder = analyse.method_folder(analyse.STUDIES[study][0], "MiniGrid-DoorKey-5x5", "a2c")
        med[cpu] = np.median([json.loads((d / "summary.json").read_text())["cpu_s"] for d in folder.glob("seed*")])
    text = (f"a median of {med['AVX-512']:.0f} CPU-seconds for A2C's ten 1M-step DoorKey runs, against "
            f"{med['AVX2']:.0f} on AVX2")
    assert text in _readme(), text


def test_the_readme_quotes_sokoban_s_ablation_against_ppo(analyse):
    """The per-cent changes of the Sokoban bullet, and the differences of the final means it names."""
    _, rows = analyse.summarise("sokoban-ppo", write=False)
    r = {row["method"]: row for row in rows}
    ppo = r["ppo"]["steps80"]
    hp, hr = (100 * (ppo - r[m]["steps80"]) / ppo for m in ("h-ppo+hp-only", "pbrs-ppo"))
    text = _readme()
    assert f"{abs(hp):.1f}% {'sooner' if hp > 0 else 'later'} than PPO" in text
    assert f"{abs(hr):.1f}% {'sooner' if hr > 0 else 'later'}, with all" in text
    lead = r["h-ppo"]["final"] - r["ppo"]["final"]
    widest = max(abs(r[a]["final"] - r[b]["final"]) for a in r for b in r)
    assert widest == pytest.approx(r["h-ppo"]["final"] - r["h-ppo+hp-only"]["final"])
    assert f"(4.4% sooner, {lead:.2f} higher)" in text
    assert f"twice the largest difference between their means ({widest:.2f}, H-PPO against HP only)" in text
    assert 1.5 < np.mean([r[m]["final_sd"] for m in r]) / widest < 2.5      # "twice"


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


def test_the_readme_quotes_lunarlander_s_grids(analyse):
    """The grid bullet: the trends and their Holm correction, the range of the settings, and the
    claims made of all of them (no Welch p below 0.05; drop-bheda alone held only at the budget)."""
    from protocol import stats as st
    t = analyse.grid_trend("lunarlander-grids")
    text = _readme()
    n, _, rho_s, p_s, rho_f, p_f = t["beta0"]
    assert (f"Over the {n} runs of the beta0 axis (H-PPO's own runs at 0.6 among them), Spearman's rho of the "
            f"steps to the mark against beta0 is {rho_s:+.2f} (p = {p_s:.2f}), and of the final score "
            f"{rho_f:+.2f} (p = {p_f:.2f})").replace("is +", "is ").replace("score +", "score ") in text
    n, _, rho_s, p_s, rho_f, p_f = t["lam"]
    assert (f"Over the {n} runs of the lambda axis rho is {rho_f:+.2f} (p = {p_f:.2f}) for the final score and "
            f"{rho_s:+.2f} (p = {p_s:.2f}) for the steps") in text
    ps = [v for axis in t.values() for v in (axis[3], axis[5])]
    assert f"takes it to {min(st.holm(ps)):.2f}: a lead" in text and min(ps) == p_f
    _, rows = analyse.summarise("lunarlander-grids", write=False)
    h = [r for r in rows if r["method"] != "ppo"]
    assert len(h) == 13 and "The thirteen H-PPO settings" in text
    assert min(r["steps80"] for r in h) == next(r["steps80"] for r in h if r["method"] == "h-ppo+beta1")
    assert max(r["steps80"] for r in h) == next(r["steps80"] for r in h if r["method"] == "h-ppo+beta0.25")
    assert all(min(r["p_steps"], r["p_final"]) >= 0.05 for r in h)
    assert [r["method"] for r in h if r["held"] >= 500_000] == ["h-ppo+drop-bheda"]
