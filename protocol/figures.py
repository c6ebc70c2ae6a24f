"""The report's figures, for print: each one as a vector PDF beside a 300-dpi PNG, fonts of at least
8 pt, and its caption in report.md (never inside the figure).  Both files carry no timestamp, no
producer and no software tag, so that the same folders give the same bytes.  Drawn: convergence
curves (Fig. 2), ablations vs beta0 / lambda (Fig. 3), per-task steps-to-80% reduction (Fig. 4),
IQM sample-efficiency curves (Fig. 5), performance profiles (Fig. 6), and from the runs' audit
logs the log-odds contributions by component (Fig. 1a) and the predicate shaping contributions
(Fig. 1b).  ``make_figures`` draws them all, each as a ``Drawn`` (its two files and its caption),
and names each one it could not draw; ``section`` writes report.md's "Figures".  No test and no
confidence band is drawn over fewer than two seeds; the caption says so where that happens.
"""
from __future__ import annotations

import contextlib
import json
import math
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from protocol import endpoints as ep
from protocol import stats as st
from protocol.aggregates import CURVE_POINTS
from protocol.comparisons import ablation_axis, kind_of, parent_of
from runkeeper.files import atomic_write

THRESHOLD_LABEL = "80% threshold"              # the captions say what it is and what the band is
BAND_LABEL = "95% bootstrap CI"
DPI = 300
MIN_PT = 8.0
# one style for every figure: nothing below MIN_PT, TrueType fonts embedded in the PDF
PRINT_STYLE = {"font.size": 9, "axes.titlesize": 9, "axes.labelsize": 9, "xtick.labelsize": MIN_PT,
               "ytick.labelsize": MIN_PT, "legend.fontsize": MIN_PT, "legend.title_fontsize": MIN_PT,
               "figure.titlesize": 9, "pdf.fonttype": 42, "ps.fonttype": 42}
NO_STAMP = {"pdf": {"CreationDate": None, "ModDate": None, "Producer": None, "Creator": None},
            "png": {"Software": None}}
STARS = "stars: Holm-adjusted p < 0.05 / 0.01 / 0.001"


class Drawn(NamedTuple):
    png: str
    pdf: str
    caption: str


def print_style():
    """The rcParams context every figure is drawn in (figures.py and components.figure)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.rc_context(PRINT_STYLE)


def _save_fig(fig, path: Path) -> None:
    """``path`` (.png) at DPI and the same name as .pdf, each written atomically, neither stamped."""
    path = Path(path)
    for fmt, target in (("pdf", path.with_suffix(".pdf")), ("png", path.with_suffix(".png"))):
        atomic_write(target, lambda fh, fmt=fmt: fig.savefig(fh, format=fmt, dpi=DPI, bbox_inches="tight",
                                                             metadata=NO_STAMP[fmt]))


def _drawn(path: Path, caption: str) -> Drawn:
    path = Path(path)
    return Drawn(str(path.with_suffix(".png")), str(path.with_suffix(".pdf")), caption)


def seeds_text(ns) -> str:
    """'1 seed', '10 seeds', '3-10 seeds' (the seeds behind a figure's numbers)."""
    ns = sorted({int(n) for n in ns})
    if not ns:
        return "no seed"
    if len(ns) == 1:
        return f"{ns[0]} seed" + ("" if ns[0] == 1 else "s")
    return f"{ns[0]}-{ns[-1]} seeds"


def _families(cs: list[dict]) -> str:
    """'the primary family (m = 15)', or 'the families a (m = 3) and b (m = 15)'."""
    fams = sorted({f"{c['family']} (m = {c['holm_m']})" for c in cs})
    if len(fams) == 1:
        return f"the family {fams[0]}"
    return f"the families {', '.join(fams[:-1])} and {fams[-1]}" if fams else "no family"


def section(figs: list[Drawn], notes: list[str]) -> str:
    """report.md's "Figures": each figure's PNG, its caption and a link to its PDF; then what was not drawn."""
    parts = [f"![{Path(d.png).stem}]({Path(d.png).name})\n\n{d.caption} [PDF]({Path(d.pdf).name})\n" for d in figs]
    return "### Figures\n\n" + "\n".join(parts) + "".join(f"\n- {n}" for n in notes) + ("\n" if notes else "")


def _mean_band(values: np.ndarray, n_boot: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Seed-mean curve and its 95% bootstrap percentile band, checkpoint by checkpoint."""
    mean = values.mean(axis=0)
    if values.shape[0] < 2:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.shape[0], (n_boot, values.shape[0]))
    boot = values[idx].mean(axis=1)           # [n_boot, T]
    return mean, np.quantile(boot, 0.025, axis=0), np.quantile(boot, 0.975, axis=0)


def _pct_text(v: float, p_adj: float) -> str:
    """'-12%**' or 'n/a' (never 'nan%'); stars only next to a number."""
    return f"{v:.0f}%{st.stars(p_adj)}" if math.isfinite(v) else "n/a"


def make_figures(out: Path, groups, thresholds, comps: list[dict], n_boot: int,
                 aggregates: dict | None = None) -> tuple[list[Drawn], list[str]]:
    """Draw the figures; return (what was drawn, notes), a note for each figure that could not be drawn."""
    with print_style():
        import matplotlib.pyplot as plt
        files, notes = fig2_curves(out, plt, groups, thresholds, comps, n_boot), []
        files += fig4_steps_reduction(out, plt, comps)
        abl = [c for c in comps if c["kind"] == "ablation" and ablation_axis(c["method"].partition("+")[2])]
        if not abl:
            notes.append("Fig. 3 not drawn: no ablation runs tagged beta<v> or lam<v> "
                         "(--ablation beta-grid / lambda-grid)")
        files += fig3_ablations(out, plt, groups, abl)
        if aggregates and "taus" in aggregates:
            files += fig5_fig6_aggregates(out, plt, aggregates, comps)
        else:
            notes.append("Figs. 5 and 6 not drawn: no pair with a baseline that improved (nothing to normalise by)")
        audit_files = audit_figures(out, groups, plt)
        if not audit_files:
            notes.append("Fig. 1 not drawn: no H-variant run has an audit.jsonl with decision or reward records "
                         "(run.py writes one unless --no-audit)")
        files += audit_files
    return files, notes


def fig2_curves(out: Path, plt, groups, thresholds, comps: list[dict], n_boot: int) -> list[Drawn]:
    """Fig. 2: convergence curves per task, one panel per base algorithm with its variants."""
    from matplotlib.patches import Patch
    files = []
    shown = ("pair", "pbrs-ppo", "rnd-ppo")
    for task in sorted({t for t, _ in groups}):
        bases = sorted({c["base"] for c in comps if c["task"] == task and c["kind"] in shown})
        if not bases:
            continue
        fig, axes = plt.subplots(1, len(bases), figsize=(5.2 * len(bases), 3.8), squeeze=False)
        ns, single = [], []
        for ax, base in zip(axes[0], bases):
            methods = [base] + [c["method"] for c in comps if c["task"] == task and c["base"] == base
                                and c["kind"] in shown]
            banded = False
            for m in methods:
                grid, values = ep.seed_matrix(groups[(task, m)])
                mean, lo, hi = _mean_band(values, n_boot)
                ns.append(values.shape[0])
                line, = ax.plot(grid, mean, label=f"{m} (n={values.shape[0]})")
                if values.shape[0] >= 2:          # no band over one seed: there is nothing to resample
                    ax.fill_between(grid, lo, hi, alpha=0.25, color=line.get_color())
                    banded = True
                else:
                    single.append(m)
            thr = thresholds[(task, base)]
            ax.axhline(thr.value, color="grey", ls="--", lw=0.8, label=f"{THRESHOLD_LABEL} = {thr.value:.3g}")
            title = f"{task}"
            for c in comps:
                if c["task"] == task and c["base"] == base and c["kind"] == "pair":
                    title = (f"{task}: {c['pair']}  Δsteps {_pct_text(c['d_steps_pct'], c['holm_p_steps'])}, "
                             f"Δfinal {_pct_text(c['d_final_pct'], c['holm_p_final'])}"
                             + (f" (abs {c['d_final_abs']:+.3g})" if not math.isfinite(c["d_final_pct"]) else ""))
            ax.set_title(title)
            ax.set_xlabel("agent steps")
            ax.set_ylabel("evaluation return (native)")
            handles, _ = ax.get_legend_handles_labels()
            if banded:
                handles.append(Patch(facecolor="grey", alpha=0.25, label=BAND_LABEL))
            ax.legend(handles=handles)
        pairs = [c for c in comps if c["task"] == task and c["kind"] == "pair"]
        caption = (f"Fig. 2, {task}: evaluation return against agent steps, one panel per base algorithm; each "
                   f"line is a method's mean over its seeds ({seeds_text(ns)}; n in the legend) and its band the "
                   f"95% bootstrap CI of that mean ({n_boot} resamples)"
                   + (f"; no band for {', '.join(single)}: one seed leaves nothing to resample" if single else "")
                   + ". Dashed: the base's 80% threshold, s0 + 80% of the gain (plateau - s0). Panel titles: the "
                   "pair's change in median steps to 80% and in mean final score (positive: the H-variant is better)"
                   + (f"; {STARS} (Welch's t-test) within {_families(pairs)}." if pairs else "."))
        path = out / f"fig2_curves_{task.replace('/', '_')}.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(_drawn(path, caption))
    return files


def fig4_steps_reduction(out: Path, plt, comps: list[dict]) -> list[Drawn]:
    """Fig. 4: per-task median steps-to-80% reduction with bootstrap CIs and Holm stars."""
    files = []
    pairs = [c for c in comps if c["kind"] == "pair"]
    if pairs:
        fig, ax = plt.subplots(figsize=(6.8, 0.45 * len(pairs) + 1.3))
        labels = [f"{c['task']}  {c['pair']}" + ("  [primary]" if c["primary"] else "") for c in pairs]
        y = np.arange(len(pairs))
        val = np.array([c["d_steps_pct"] for c in pairs], dtype=float)
        lo = np.array([c["d_steps_lo"] for c in pairs], dtype=float)
        hi = np.array([c["d_steps_hi"] for c in pairs], dtype=float)
        two = np.array([min(c["n_base"], c["n_h"]) >= 2 for c in pairs])   # no CI over one seed
        ok = np.isfinite(val)
        err_ok = ok & np.isfinite(lo) & np.isfinite(hi) & two
        ax.barh(y[ok], val[ok], color="tab:blue", alpha=0.8)
        if err_ok.any():
            ax.errorbar(val[err_ok], y[err_ok], xerr=np.abs(np.vstack([val[err_ok] - lo[err_ok], hi[err_ok] - val[err_ok]])),
                        fmt="none", ecolor="black", capsize=3, lw=0.8)
        for yi, c, v, h, e in zip(y, pairs, val, hi, err_ok):
            if not math.isfinite(v):
                ax.text(0, yi, " n/a", va="center", fontsize=MIN_PT, color="dimgrey")
                continue
            s = st.stars(c["holm_p_steps"]) if e else ""
            if s:
                ax.text(np.nanmax([v, h, 0.0]), yi, " " + s, va="center", fontsize=10)
        ax.axvline(0, color="black", lw=0.8)
        ax.set_yticks(y, labels)
        ax.set_xlabel("median reduction in steps to 80% (%)  [positive: H-variant faster]")
        ns = [n for c in pairs for n in (c["n_base"], c["n_h"])]
        thin = [lab for lab, t in zip(labels, two) if not t]
        caption = ("Fig. 4: each pair's reduction in median steps to 80% (the threshold s0 + 80% of the base's gain "
                   f"(plateau - s0); positive: the H-variant gets there in fewer steps), {seeds_text(ns)} per arm; "
                   f"bars: 95% bootstrap CI; {STARS} (Welch's t-test) within {_families(pairs)}; n/a where the "
                   "baseline never improved"
                   + (f"; no CI and no test for {', '.join(thin)}: an arm has one seed" if thin else "") + ".")
        path = out / "fig4_steps_reduction.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(_drawn(path, caption))
    return files


def fig3_ablations(out: Path, plt, groups, abl: list[dict]) -> list[Drawn]:
    """Fig. 3: final score vs beta0 and vs lambda (ablation runs tagged beta<v> / lam<v>)."""
    files = []
    for task, h in sorted({(c["task"], c["method"].partition("+")[0]) for c in abl}):
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        ns, mine = [], []
        for ax, axis in zip(axes, ("beta0", "lam")):
            pts = []
            for c in abl:
                a = ablation_axis(c["method"].partition("+")[2])
                if c["task"] == task and c["method"].startswith(h + "+") and a and a[0] == axis:
                    finals = [r.returns[-ep.FINAL_EVALS:].mean() for r in groups[(task, c["method"])]]
                    lo_, hi_ = st.mean_ci(finals) if len(finals) > 1 else (np.nan, np.nan)
                    ns.append(len(finals))
                    mine.append(c)
                    pts.append((a[1], float(np.mean(finals)), lo_, hi_,
                                st.stars(c["holm_p_final"]) if len(finals) > 1 else ""))
            if not pts:
                ax.set_visible(False)
                continue
            pts.sort()
            x, m, lo_, hi_, s = (np.array(v) if i < 4 else v for i, v in enumerate(zip(*pts)))
            ax.plot(x, m, marker="o", label=h)
            ci = np.isfinite(lo_) & np.isfinite(hi_)   # a point over one seed gets no bar
            if ci.any():
                ax.errorbar(x[ci], m[ci], yerr=np.abs(np.vstack([m[ci] - lo_[ci], hi_[ci] - m[ci]])), fmt="none",
                            capsize=3, ecolor=ax.lines[-1].get_color())
            for xi, mi, si in zip(x, m, s):
                if si:
                    ax.annotate(si, (xi, mi), textcoords="offset points", xytext=(4, 4))
            base = parent_of(h)
            if (task, base) in groups:
                fb = [r.returns[-ep.FINAL_EVALS:].mean() for r in groups[(task, base)]]
                ax.axhline(np.mean(fb), color="grey", ls="--", label=f"{base} (base)")
            ax.set_title(f"{task} {h}")
            ax.set_xlabel("beta0" if axis == "beta0" else "lambda")
            ax.set_ylabel("final score (mean of last 5 evals)")
            ax.legend()
        caption = (f"Fig. 3, {task} {h}: final score (mean of the last {ep.FINAL_EVALS} evaluations) against beta0 "
                   f"and against lambda, the mean over {seeds_text(ns)} with its 95% bootstrap CI (none over one "
                   f"seed); dashed: the base's mean. {STARS} (Welch's t-test against the base) within "
                   f"{_families(mine)}.")
        path = out / f"fig3_ablation_{task.replace('/', '_')}_{h}.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(_drawn(path, caption))
    return files


def fig5_fig6_aggregates(out: Path, plt, aggregates: dict, comps: list[dict] = ()) -> list[Drawn]:
    """Figs. 5 and 6: IQM sample-efficiency curves and performance profiles (rliable's method)."""
    from matplotlib.patches import Patch
    files = []
    colours = {"base": "tab:grey", "h": "tab:blue"}
    names = {"base": "base algorithms", "h": "H-variants"}
    pairs = [c for c in comps if c["kind"] == "pair"]
    ns = [n for c in pairs for n in (c["n_base"], c["n_h"])]
    over = f" over {len(pairs)} pairs, {seeds_text(ns)} per arm" if pairs else ""
    for key, stem, xs in (("curve", "fig5_iqm_curves", np.linspace(0, 100, CURVE_POINTS)),
                          ("profile", "fig6_performance_profiles", aggregates["taus"])):
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        banded = False
        for side in ("base", "h"):
            v, lo, hi = aggregates[side][key]
            ax.plot(xs, v, color=colours[side], label=names[side])
            if np.nanmax(np.asarray(hi) - np.asarray(lo), initial=0.0) > 0:   # no band where nothing varied
                ax.fill_between(xs, lo, hi, color=colours[side], alpha=0.25)
                banded = True
        if key == "curve":
            ax.axhline(1.0, color="black", ls=":", lw=0.8, label="baseline plateau")
            ax.set_xlabel("share of the budget (%)")
            ax.set_ylabel("IQM of normalised return")
        else:
            ax.set_xlabel("normalised final score tau (1 = the baseline's plateau)")
            ax.set_ylabel("fraction of runs with score > tau")
        handles, _ = ax.get_legend_handles_labels()
        if banded:
            handles.append(Patch(facecolor="grey", alpha=0.25, label="band: 95% stratified bootstrap CI"))
        ax.legend(handles=handles)
        what = ("Fig. 5: IQM sample-efficiency curves, the interquartile mean over runs of the return normalised "
                "as (return - s0)/(plateau - s0) by each pair's baseline, against the share of the budget"
                if key == "curve" else
                "Fig. 6: performance profiles, the fraction of runs whose normalised final score exceeds tau")
        caption = (f"{what}{over}; bands: 95% stratified bootstrap CI (runs resampled within each task and method; "
                   "rliable's method)" + ("" if banded else ", none drawn: no resample differed") + "; no test.")
        path = out / f"{stem}.png"
        _save_fig(fig, path)
        plt.close(fig)
        files.append(_drawn(path, caption))
    return files


def _read_audit(folder: Path) -> tuple[dict, list[dict]]:
    """(header, records) of a run's audit.jsonl (runkeeper/audit.py); ({}, []) when there is none."""
    path = Path(folder) / "audit.jsonl"
    header, records = {}, []
    if not path.exists():
        return header, records
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue                              # a line being written
        if rec.get("kind") == "header":
            header = rec
        else:
            records.append(rec)
    return header, records


def audit_figures(out: Path, groups, plt, bins: int = 5) -> list[Drawn]:
    """Fig. 1a: mean per-component log-odds contribution beta_t w_k h_hat_k(s, a) of the chosen
    action, by action (red: the prior raised that action's odds, blue: lowered them).
    Fig. 1b: mean per-predicate shaping increment lambda alpha_j (gamma psi_j(s') - psi_j(s)) over
    five phases of training; a white dot where the per-seed means differ from 0 (Wilcoxon signed-rank,
    p < 0.05, across seeds; none over fewer than two seeds)."""
    files = []
    for (task, method), runs in sorted(groups.items()):
        if kind_of(method) != "pair":
            continue
        audits = [(r, *_read_audit(r.path)) for r in runs]
        audits = [(r, h, recs) for r, h, recs in audits if recs]
        if not audits:
            continue
        header = audits[0][1]
        comps = header.get("components") or ["sama", "dana", "bheda", "danda"]
        # sampled decisions only: an argmax decision (DQN's greedy branch) moves no probability
        dec = [rec for _, _, recs in audits for rec in recs if rec.get("kind") == "decision" and "log_odds" in rec]
        if dec:
            n_act = max(rec["action"] for rec in dec) + 1
            names = header.get("action_names") or []
            mat = np.full((n_act, len(comps) + 1), np.nan)
            for a in range(n_act):
                rs = [rec for rec in dec if rec["action"] == a]
                if rs:
                    mat[a, :-1] = [np.mean([rec["components"].get(c, 0.0) for rec in rs]) for c in comps]
                    mat[a, -1] = np.mean([rec["log_odds"] for rec in rs])
            lim = float(np.nanmax(np.abs(mat))) if np.isfinite(mat).any() else 1.0
            fig, ax = plt.subplots(figsize=(1.2 * (len(comps) + 1) + 2, 0.35 * n_act + 1.5))
            im = ax.imshow(mat, cmap="RdBu_r", vmin=-lim or -1, vmax=lim or 1, aspect="auto")
            ax.set_xticks(range(len(comps) + 1), list(comps) + ["total log-odds"])
            ax.set_yticks(range(n_act), [names[a] if a < len(names) else str(a) for a in range(n_act)])
            fig.colorbar(im, ax=ax, label="mean log-odds change of the chosen action")
            ax.set_title(f"{task} {method}")
            caption = (f"Fig. 1a, {task} {method}: the mean contribution beta_t w_k h_hat_k(s, a) of each component "
                       "of the prior to the log-odds of the chosen action, by action, and their total (red: the "
                       "prior raised that action's odds, blue: lowered them); over the "
                       f"{len(dec)} audited decisions with a log-odds record of {seeds_text([len(audits)])}; "
                       "a description, no test.")
            path = out / f"fig1a_logodds_{task.replace('/', '_')}_{method}.png"
            _save_fig(fig, path)
            plt.close(fig)
            files.append(_drawn(path, caption))
        preds = header.get("predicates") or []
        rew = [(r.seed, rec) for r, _, recs in audits for rec in recs if rec.get("kind") == "reward"]
        if rew and preds:
            budget = max(r.budget for r, _, _ in audits) or 1
            seeds = sorted({s for s, _ in rew})
            cell = np.full((len(seeds), len(preds), bins), np.nan)      # per-seed mean increment
            for i, s in enumerate(seeds):
                for b in range(bins):
                    rs = [rec for ss, rec in rew if ss == s and min(bins - 1, int(bins * rec["step"] / budget)) == b]
                    if rs:
                        cell[i, :, b] = [np.mean([rec["increments"].get(p, 0.0) for rec in rs]) for p in preds]
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mean = np.nanmean(cell, axis=0)
            lim = float(np.nanmax(np.abs(mean))) if np.isfinite(mean).any() else 1.0
            fig, ax = plt.subplots(figsize=(6, 0.45 * len(preds) + 1.5))
            im = ax.imshow(mean, cmap="RdBu_r", vmin=-lim or -1, vmax=lim or 1, aspect="auto")
            for j in range(len(preds)):
                for b in range(bins):
                    v = cell[:, j, b]
                    v = v[np.isfinite(v)]
                    if len(v) >= 2 and st.wilcoxon_p(np.zeros(len(v)), v) < 0.05:   # no test over one seed
                        ax.plot(b, j, "o", color="white", markeredgecolor="black", ms=6)
            ax.set_yticks(range(len(preds)), preds)
            ax.set_xticks(range(bins), [f"{100 * b // bins}-{100 * (b + 1) // bins}%" for b in range(bins)])
            ax.set_xlabel("phase of training (share of the budget)")
            fig.colorbar(im, ax=ax, label="mean shaping increment (ΔPhi term)")
            ax.set_title(f"{task} {method}")
            n = len(seeds)
            test = (f"White dot: the per-seed means of that cell differ from 0 (two-sided Wilcoxon signed-rank over "
                    f"the {n} seeds, p < 0.05, each cell tested on its own, no multiplicity correction; with {n} "
                    f"seeds the smallest possible p is {2 / 2 ** n:.3g})." if n >= 2 else
                    "No Wilcoxon test is drawn: with one seed there is no spread across seeds to test.")
            caption = (f"Fig. 1b, {task} {method}: the mean shaping increment lambda alpha_j (gamma psi_j(s') - "
                       f"psi_j(s)) of each predicate over {bins} phases of training, "
                       + (f"the mean over {n} seeds of the per-seed means" if n >= 2 else "from one seed's audit trail")
                       + f". {test}")
            path = out / f"fig1b_phi_{task.replace('/', '_')}_{method}.png"
            _save_fig(fig, path)
            plt.close(fig)
            files.append(_drawn(path, caption))
    return files
