"""Why an H-variant lost (or won) against its base on a task: the measurements README "Results"
quotes, from the run folders under results/diagnosis/<study>/ and results/small/.

    python results/diagnosis/analyse.py                 # every study below
    python results/diagnosis/analyse.py cartpole-ppo    # one

For each method of a study: the final score (mean of the last five evaluations) as mean ± sd over
seeds, the steps to 80% of the base's gain (protocol/endpoints.py: first crossing, interpolated, the
budget where never crossed) as median, Welch's p against the base (scipy), the same mark read as
"held" (the first evaluation from which every later one stays at or above it; the budget where
none does; not an endpoint of the paper, a check on what a first crossing counts), the number of
seeds that cross the mark at all ("hit"), the number that end above it, the mean evaluation of
the first fifth of the budget (after the first evaluation, which every method of a seed shares)
with Welch's p against the base, and two readings of the prior's effect over training:

  KL      the logged KL(pi' || pi_theta) of the rollouts (train.csv's kl_biased_vs_base; H-SAC's
          sir_kl, the KL of its SIR pick against a uniform one over the candidates), mean over
          three phases: before 1/3 of the budget, up to the start of the anneal (65%), and the
          anneal (the last 35%, where beta_t falls to 0);
  anneal  the mean evaluation over [50%, 65%) of the budget against [85%, 100%]: a drop that only
          the H-variant shows would be the prior being taken away.

One reading of the shaping's scale is printed under each study: from the audit trail of seed 0 of
the study's first H-variant (committed in results/small), the mean |lambda dPhi, dPhi = gamma Phi(s') - Phi(s)|
over the audited steps against the mean |r| of the environment's own reward there.

train.csv is not committed (it is large); the KL phases are written to <study>/kl.csv when the
train.csv files are there and read back from it otherwise, so the committed folders reproduce
every figure.
"""
from __future__ import annotations

import csv
import json
import sys
import warnings
from pathlib import Path

import numpy as np
from scipy import stats

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from protocol import endpoints as ep  # noqa: E402

#: study name -> (runs folders, searched in order for each method; task; base; methods compared with it)
STUDIES = {
    "cartpole-ppo": (HERE / "cartpole-ppo", "CartPole-v1", "ppo", ("h-ppo", "h-ppo+hp-only", "h-ppo+hr-only")),
    "cartpole-dqn": (ROOT / "results" / "small", "CartPole-v1", "dqn", ("h-dqn", "h-dqn+hp-only")),
    "doorkey-ppo": (ROOT / "results" / "small", "MiniGrid-DoorKey-5x5", "ppo", ("h-ppo", "h-ppo+hp-only", "pbrs-ppo")),
    "lunarlander-ppo": ((HERE / "lunarlander-ppo", ROOT / "results" / "small"), "LunarLander-v2", "ppo",
                        ("h-ppo", "h-ppo+hp-only", "h-ppo+hr-only", "pbrs-ppo", "rnd-ppo")),
    "pendulum-sac": (ROOT / "results" / "small", "Pendulum-v1", "sac", ("h-sac",)),
    "doorkey-a2c": (ROOT / "results" / "small", "MiniGrid-DoorKey-5x5", "a2c", ("h-a2c",)),
    "doorkey-a2c-150k": (HERE / "doorkey-a2c-150k", "MiniGrid-DoorKey-5x5", "a2c",
                         ("h-a2c", "h-a2c+hp-only", "h-a2c+hr-only")),
    "sokoban-ppo": (ROOT / "results" / "small", "Sokoban-7x7", "ppo", ("h-ppo", "h-ppo+hp-only", "pbrs-ppo")),
    # H-PPO's beta0 and lambda grids and its component drops (--ablation beta-grid,lambda-grid,drops),
    # five seeds each beside PPO and H-PPO, all on one AVX-512 machine, with the study's flags
    "lunarlander-grids": (HERE / "lunarlander-grids", "LunarLander-v2", "ppo",
                          ("h-ppo",) + tuple(f"h-ppo+{t}" for t in ("beta0.25", "beta0.5", "beta0.75", "beta1", "lam0.25",
                                                                   "lam0.5", "lam0.75", "lam1", "drop-sama", "drop-dana",
                                                                   "drop-bheda", "drop-danda"))),
    # A2C's ten 1M seeds rerun on the AVX-512 machine that ran H-A2C's (the bundle's A2C ran on AVX2)
    "doorkey-a2c-avx512": ((HERE / "doorkey-a2c-avx512", ROOT / "results" / "small"), "MiniGrid-DoorKey-5x5", "a2c",
                           ("h-a2c",)),
}
#: studies whose base never leaves its first evaluation, so that 80% of its own gain is no mark, or that
#: check the bundle's pair on other runs of its base: they take the mark of the named study instead
#: (here the 1M-step pair's, where A2C does learn)
MARK_FROM = {"doorkey-a2c-150k": "doorkey-a2c", "doorkey-a2c-avx512": "doorkey-a2c"}
#: studies whose audit trails are read for the prior's push on the acts that reach a subgoal: the
#: predicates whose rise marks one (DoorKey: picking up the key, unlocking the door; Sokoban: a box
#: pushed onto a goal)
SUBGOALS = {"doorkey-a2c-150k": ("has_key", "door_unlocked"), "doorkey-a2c": ("has_key", "door_unlocked"),
            "sokoban-ppo": ("boxes_on_goals",)}
PHASES = ((0.0, 1 / 3), (1 / 3, 0.65), (0.65, 1.0 + 1e-9))
#: train.csv's estimate of KL(pi' || pi_theta): the discrete learners' exact one, H-SAC's from its
#: SIR pick over the K candidates (hp_hr/sir.py)
KL_COLUMNS = ("kl_biased_vs_base", "sir_kl")


def method_folder(roots, task: str, method: str) -> Path:
    """The first of a study's runs folders that holds ``method`` (the first one if none does)."""
    roots = (roots,) if isinstance(roots, Path) else tuple(roots)
    return next((r / task / method for r in roots if (r / task / method).is_dir()), roots[0] / task / method)


def runs(roots, task: str, method: str) -> list[ep.RunRecord]:
    out = []
    for d in sorted(method_folder(roots, task, method).glob("seed*")):
        try:
            out.append(ep.load_run(d))
        except ep.RunFolderError:
            pass                                   # unfinished or failed: not used, as in the report
    return out


def kl_phases(run: ep.RunRecord) -> list[float] | None:
    """Mean logged KL(pi' || pi_theta) in each phase of the budget, from train.csv."""
    path = Path(run.path) / "train.csv"
    if not path.exists():
        return None
    rows = list(csv.DictReader(path.open()))
    col = next((c for c in KL_COLUMNS if rows and c in rows[0]), None)
    rows = [r for r in rows if col and r.get(col) not in (None, "", "nan")]
    if not rows:
        return None
    step = np.array([float(r["step"]) for r in rows]) / run.budget
    kl = np.array([float(r[col]) for r in rows])
    return [float(kl[(step >= a) & (step < b)].mean()) if ((step >= a) & (step < b)).any() else float("nan")
            for a, b in PHASES]


def kl_table(name: str, root, task: str, methods, write: bool = True) -> dict[tuple[str, int], list[float]]:
    """(method, seed) -> KL by phase, computed from train.csv where present, cached in kl.csv
    (rewritten only with ``write``)."""
    cache = HERE / name / "kl.csv"
    table: dict[tuple[str, int], list[float]] = {}
    if cache.exists():
        for r in csv.DictReader(cache.open()):
            table[(r["method"], int(r["seed"]))] = [float(r[f"phase{k}"]) for k in range(len(PHASES))]
    fresh = False
    for m in methods:
        for run in runs(root, task, m):
            got = kl_phases(run)
            if got is not None:
                table[(m, run.seed)], fresh = got, True
    if fresh and table and write:
        cache.parent.mkdir(parents=True, exist_ok=True)
        with cache.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["method", "seed"] + [f"phase{k}" for k in range(len(PHASES))])
            for (m, s), v in sorted(table.items()):
                w.writerow([m, s] + [f"{x:.6g}" for x in v])
    return table


def subgoal_push(name: str, write: bool = True) -> dict[str, tuple[int, float, float]]:
    """method -> (audited decisions that reached a subgoal, their mean pi'(a|s) / pi(a|s), the same
    ratio over every other audited decision), over all seeds, from the audit trails (each audited
    decision is followed by its reward record, whose per-predicate increments say whether a
    predicate in ``SUBGOALS[name]`` rose); cached in <study>/push.csv like kl.csv."""
    root, task, _, methods = STUDIES[name]
    cache = HERE / name / "push.csv"
    per_seed: dict[tuple[str, int], list[float]] = {}
    if cache.exists():
        for r in csv.DictReader(cache.open()):
            per_seed[(r["method"], int(r["seed"]))] = [float(r[k]) for k in ("n_event", "sum_event", "n_other", "sum_other")]
    fresh = False
    for m in methods:
        for run in runs(root, task, m):
            path = Path(run.path) / "audit.jsonl"
            if not path.exists():
                continue
            rows = [json.loads(line) for line in path.open()]
            decided = {r["step"]: r for r in rows if r.get("kind") == "decision"}
            acc = [0.0, 0.0, 0.0, 0.0]
            for r in rows:
                d = decided.get(r["step"]) if r.get("kind") == "reward" else None
                if d is None:
                    continue
                event = any(r["increments"].get(k, 0.0) > 0 for k in SUBGOALS[name])
                acc[0 if event else 2] += 1
                acc[1 if event else 3] += d["p_prior"] / d["p_base"]
            if acc[0] + acc[2]:
                per_seed[(m, run.seed)], fresh = acc, True
    if fresh and write:
        with cache.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["method", "seed", "n_event", "sum_event", "n_other", "sum_other"])
            for (m, seed), v in sorted(per_seed.items()):
                w.writerow([m, seed] + [f"{x:.10g}" for x in v])
    out = {}
    for m in methods:
        tot = np.zeros(4)
        for (mm, _), v in per_seed.items():
            if mm == m:
                tot += v
        if tot[0] and tot[2]:
            out[m] = (int(tot[0]), float(tot[1] / tot[0]), float(tot[3] / tot[2]))
    return out


def shaping_scale(roots, task: str, method: str) -> tuple[float, int] | None:
    """(mean |shaping term| / mean |env reward|, steps) over the audited steps of seed 0's run."""
    path = method_folder(roots, task, method) / "seed0" / "audit.jsonl"
    if not path.exists():
        return None
    rows = [json.loads(line) for line in path.open()]
    rewards = np.array([r["reward"] for r in rows if r.get("kind") == "reward"], dtype=np.float64)
    shaped = np.array([r["shaped"] for r in rows if r.get("kind") == "reward"], dtype=np.float64)
    if not len(rewards) or not np.abs(rewards).mean() > 0:
        return None
    return float(np.abs(shaped - rewards).mean() / np.abs(rewards).mean()), len(rewards)


def steps_held(run: ep.RunRecord, threshold: float) -> float:
    """Steps of the first evaluation from which every later one is at or above ``threshold``."""
    below = np.nonzero(run.returns < threshold)[0]
    if len(below) == 0:
        return float(run.steps[0])
    i = int(below[-1]) + 1
    return float(run.steps[i]) if i < len(run.steps) else float(run.budget)


def window_mean(run: ep.RunRecord, a: float, b: float) -> float:
    sel = (run.steps >= a * run.budget) & (run.steps <= b * run.budget)
    return float(np.mean(run.returns[sel])) if sel.any() else float("nan")


def welch(a: np.ndarray, b: np.ndarray) -> float:
    """Welch's p (scipy); nan where both samples are constant (e.g. every seed at 0). Where one of
    them is, scipy's warning about its moments is silenced: a zero variance is exact there."""
    if np.ptp(a) == 0 and np.ptp(b) == 0:
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def summarise(name: str, write: bool = True) -> tuple[ep.Threshold | None, list[dict]]:
    """The study's threshold and one row per method (the base first) with every figure printed;
    ``write`` lets it refresh the study's kl.csv."""
    root, task, base, methods = STUDIES[name]
    base_runs = runs(root, task, base)
    if not base_runs:
        return None, []
    thr = ep.baseline_threshold(base_runs)
    if name in MARK_FROM:
        other = STUDIES[MARK_FROM[name]]
        marked = runs(other[0], other[1], other[2])
        if not marked:
            return None, []
        thr = ep.baseline_threshold(marked)
    kl = kl_table(name, root, task, methods, write)

    def crossing(rs):
        """(steps to the mark per seed, the budget where never crossed; whether each seed crossed)"""
        got = [ep.steps_to_threshold(r.steps, r.returns, thr.value, r.budget) for r in rs]
        return np.array([g[0] for g in got]), np.array([g[1] for g in got], dtype=bool)

    b_final = np.array([ep.final_score(r.returns) for r in base_runs])
    b_steps, _ = crossing(base_runs)
    b_early = np.array([window_mean(r, 1e-9, 0.20) for r in base_runs])
    rows = []
    for m in (base, *methods):
        rs = base_runs if m == base else runs(root, task, m)
        row = {"method": m, "n": len(rs)}
        rows.append(row)
        if not rs:
            continue
        final = np.array([ep.final_score(r.returns) for r in rs])
        steps, hit = crossing(rs)
        early = np.array([window_mean(r, 1e-9, 0.20) for r in rs])
        compared = m != base and len(rs) > 1
        phases = np.array([kl[(m, r.seed)] for r in rs if (m, r.seed) in kl])
        row.update(
            final=float(np.mean(final)), final_sd=float(np.std(final, ddof=1)) if len(final) > 1 else 0.0,
            p_final=welch(final, b_final) if compared else float("nan"),
            steps80=float(np.median(steps)),
            p_steps=welch(steps, b_steps) if compared else float("nan"),
            held=float(np.median([steps_held(r, thr.value) for r in rs])),
            crossed=int(hit.sum()),
            earliest=float(steps[hit].min()) if hit.any() else float("nan"),   # the first seed to cross
            ends_above=int(sum(f >= thr.value for f in final)),
            early=float(np.mean(early)),
            p_early=welch(early, b_early) if compared else float("nan"),
            before=float(np.mean([window_mean(r, 0.50, 0.65) for r in rs])),
            after=float(np.mean([window_mean(r, 0.85, 1.0) for r in rs])),
            kl=[float(v) for v in np.nanmean(phases, axis=0)] if len(phases) else None,
        )
    # how many seeds cross at all, by Fisher's exact test: the full H-variant (the study's first method)
    # against the base, and the ablations against the full H-variant (is either half enough?)
    def fisher(a, b):
        return float(stats.fisher_exact([[a["crossed"], a["n"] - a["crossed"]], [b["crossed"], b["n"] - b["crossed"]]]).pvalue)
    full = next((r for r in rows if r["method"] == methods[0] and r["n"]), None)
    for r in rows:
        if full is not None and r["method"] in methods[1:] and r["n"]:
            r["p_hit_vs_full"] = fisher(full, r)
    if full is not None and rows[0]["n"]:
        full["p_hit_vs_base"] = fisher(full, rows[0])
    return thr, rows


def grid_trend(name: str) -> dict[str, tuple[int, int, float, float, float, float]]:
    """axis ("beta0", "lam") -> (runs, distinct values, Spearman's rho and p of steps to the mark against
    the axis' value, the same for the final score), over the study's runs that differ from its full
    H-variant only in that axis (--ablation beta-grid / lambda-grid, with the full H-variant itself
    at its default value, once, where a grid value repeats it); axes with fewer than three values
    are left out."""
    root, task, _, methods = STUDIES[name]
    thr, _ = summarise(name, write=False)
    full = runs(root, task, methods[0])
    if thr is None or not full:
        return {}
    loaded = [(r, r.config.get("args", {})) for r in full + [r for m in methods[1:] for r in runs(root, task, m)]]
    default = loaded[0][1]
    out = {}
    for axis, other in (("beta0", "lam"), ("lam", "beta0")):
        points, seen = [], set()
        for r, a in loaded:
            if a.get("drop") or a.get(other) != default.get(other) or (a.get(axis), r.seed) in seen:
                continue
            seen.add((a.get(axis), r.seed))
            points.append((float(a[axis]), ep.steps_to_threshold(r.steps, r.returns, thr.value, r.budget)[0],
                           ep.final_score(r.returns)))
        x = np.array(points)
        if len(x) and len(set(x[:, 0])) >= 3:
            st, fi = stats.spearmanr(x[:, 0], x[:, 1]), stats.spearmanr(x[:, 0], x[:, 2])
            out[axis] = (len(x), len(set(x[:, 0])), float(st.statistic), float(st.pvalue),
                         float(fi.statistic), float(fi.pvalue))
    return out


def analyse(name: str) -> None:
    root, task, base, _ = STUDIES[name]
    thr, rows = summarise(name)
    if thr is None:
        where = f" (or no base runs of {MARK_FROM[name]}, whose mark it takes)" if name in MARK_FROM else ""
        print(f"{name}: no finished {base} runs under {root}{where}")
        return
    source = f"the mark of {MARK_FROM[name]}" if name in MARK_FROM else "threshold"
    print(f"{name}: {task}, base {base} ({rows[0]['n']} seeds); {source} {thr.value:.3f} "
          f"(s0 {thr.s0:.3f}, plateau {thr.plateau:.3f})")
    print(f"  {'method':16s} {'n':>2s} {'final mean ± sd':>18s} {'p':>6s} {'steps80 med':>11s} {'p':>6s} "
          f"{'held med':>9s} {'hit':>3s} {'end>':>4s} {'early':>9s} {'p':>6s} {'anneal: 50-65% -> 85-100%':>26s}  "
          f"KL(pi'||pi) by phase (<1/3, <65%, anneal)")
    for r in rows:
        if not r["n"]:
            print(f"  {r['method']:16s}  0 (no finished runs yet)")
            continue
        kl_text = " ".join(f"{v:.4f}" for v in r["kl"]) if r["kl"] else "-"
        print(f"  {r['method']:16s} {r['n']:2d} {r['final']:9.3f} ± {r['final_sd']:6.3f} {r['p_final']:6.3f} "
              f"{r['steps80']:11.0f} {r['p_steps']:6.3f} {r['held']:9.0f} {r['crossed']:3d} {r['ends_above']:4d} "
              f"{r['early']:9.3f} {r['p_early']:6.3f} "
              f"{r['before']:12.3f} -> {r['after']:9.3f}  {kl_text}")
    if len(rows) > 1 and "p_hit_vs_base" in rows[1]:
        full, b = rows[1], rows[0]
        print(f"  {full['method']}: {full['crossed']} of {full['n']} seeds cross the mark, against {b['crossed']} of "
              f"{b['n']} for {b['method']} (Fisher's exact p = {full['p_hit_vs_base']:.3f})")
    for r in rows:
        if "p_hit_vs_full" in r:
            full = rows[1]                                   # the study's first method (summarise)
            print(f"  {r['method']}: {r['crossed']} of {r['n']} seeds cross the mark, against {full['crossed']} of "
                  f"{full['n']} for {full['method']} (Fisher's exact p = {r['p_hit_vs_full']:.3f})")
    for m, (n, at_event, elsewhere) in (subgoal_push(name).items() if name in SUBGOALS else ()):
        print(f"  {m}: pi'(a|s) / pi(a|s) = {at_event:.3f} on the {n} audited decisions that reached a subgoal "
              f"({', '.join(SUBGOALS[name])} rose), {elsewhere:.4f} on the others")
    for axis, (n, k, rho_s, p_s, rho_f, p_f) in grid_trend(name).items():
        print(f"  {axis} grid ({n} runs, {k} values): Spearman's rho against steps to the mark {rho_s:+.2f} "
              f"(p = {p_s:.2f}), against the final score {rho_f:+.2f} (p = {p_f:.2f})")
    h = STUDIES[name][3][0]
    scale = shaping_scale(root, task, h)
    if scale is not None:
        print(f"  shaping: mean |lambda (gamma Phi' - Phi)| / mean |r| = {scale[0]:.4f} over the {scale[1]} "
              f"audited steps of {h} seed 0")


def main(argv: list[str]) -> int:
    names = argv or list(STUDIES)
    unknown = [n for n in names if n not in STUDIES]
    if unknown:
        print(f"analyse.py: unknown study {unknown[0]!r}; choose from {', '.join(STUDIES)}", file=sys.stderr)
        return 2
    for n in names:
        analyse(n)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
