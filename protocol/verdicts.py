"""What each measured pair can say about the paper: its verdict and the power of its test.

A row of the report's comparisons says "n.s." whether its seeds could have seen the paper's effect
or not. This module puts three words and two power figures beside each pair's Δ% and CI:

- **shown**: the 95% CI of the Δ% excludes 0 and the Holm-adjusted p is below 0.05;
- **consistent with** the paper: the paper's figure lies inside the CI;
- **refuted** (at this budget): the paper's figure lies outside the CI;

and, from the spreads observed, the smallest change this many seeds would detect with 80% power
(``detectable``, in % of the base mean) and the power against the paper's own figure, both for
the Welch test at the Holm-adjusted level of the pair's family at its first step (0.05 / m). The
power is that of Welch's statistic under a true mean difference delta: a noncentral t with the
Welch-Satterthwaite degrees of freedom and noncentrality delta / sqrt(s_b^2/n_b + s_h^2/n_h), the
two arms' standard deviations taken as the truth.

The steps endpoint is read twice: steps-to-80% interpolates linearly between the two evaluations
around the crossing (the report's reading, protocol/endpoints.py);
``protocol.endpoints.steps_first_evaluation`` is the step of the first evaluation at or above
the mark, with no interpolation. The second reading's Δ%, CI and Welch p stand beside the first so
that a reader sees whether a verdict depends on the interpolation; its words come from its CI
alone ("shown" needs an adjusted p, which only the planned reading has).
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
from scipy import optimize, stats

from protocol import stats as st

ALPHA = 0.05
POWER = 0.80


def welch_power(delta: float, sd_b: float, sd_h: float, n_b: int, n_h: int, alpha: float) -> float:
    """Power of the two-sided Welch t-test against a true mean difference ``delta``."""
    if min(n_b, n_h) < 2 or not all(math.isfinite(v) for v in (delta, sd_b, sd_h)):
        return float("nan")
    vb, vh = sd_b * sd_b / n_b, sd_h * sd_h / n_h
    if vb + vh == 0:
        return 1.0 if delta != 0 else alpha
    df = (vb + vh) ** 2 / (vb * vb / (n_b - 1) + vh * vh / (n_h - 1))
    ncp = abs(delta) / math.sqrt(vb + vh)        # the power is the same for either sign
    crit = stats.t.ppf(1 - alpha / 2, df)
    wrong_tail = stats.nct.cdf(-crit, df, ncp)     # scipy gives nan where it is below ~1e-300
    return float(stats.nct.sf(crit, df, ncp) + (wrong_tail if math.isfinite(wrong_tail) else 0.0))


def detectable(sd_b: float, sd_h: float, n_b: int, n_h: int, alpha: float, power: float = POWER) -> float:
    """The smallest mean difference that the Welch test detects with ``power`` (same units as the sds)."""
    if min(n_b, n_h) < 2 or not (math.isfinite(sd_b) and math.isfinite(sd_h)) or sd_b + sd_h == 0:
        return float("nan")
    scale = math.sqrt(sd_b * sd_b / n_b + sd_h * sd_h / n_h)
    return float(optimize.brentq(lambda d: welch_power(d, sd_b, sd_h, n_b, n_h, alpha) - power,
                                 1e-9 * scale, 20 * scale, xtol=1e-12 * scale))   # ncp 20: power 1


def verdict(lo: float, hi: float, adj_p: float | None, paper: float) -> str:
    """The words for one endpoint: 'shown' and/or 'consistent with' or 'refuted'; '' without a CI."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return ""
    words = []
    if (lo > 0 or hi < 0) and adj_p is not None and math.isfinite(adj_p) and adj_p < ALPHA:
        words.append("shown")
    if math.isfinite(paper):
        words.append("consistent with" if lo <= paper <= hi else "refuted")
    return ", ".join(words)


def _reduction(b, h, axis=-1):
    """Δsteps% of the medians, as the report's steps endpoint (lower is better)."""
    mb = np.median(b, axis=axis)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (mb - np.median(h, axis=axis)) / mb * 100


def _sd(se: float, n: int) -> float:
    return se * math.sqrt(n) if math.isfinite(se) and n > 1 else float("nan")


def _pct(x: float, base: float) -> float:
    return 100.0 * x / abs(base) if math.isfinite(x) and math.isfinite(base) and base != 0 else float("nan")


def pair_row(c: dict, first_b: Sequence[float], first_h: Sequence[float], paper: tuple[float, float],
             n_boot: int = st.N_BOOT) -> dict:
    """The verdict row of one comparison ``c`` (a row of comparisons.csv), with the first-evaluation
    steps of its two arms and the paper's (Δsteps%, Δfinal%) for the pair."""
    alpha = ALPHA / max(int(c["holm_m"]), 1)
    row = {"task": c["task"], "pair": c["pair"], "family": c["family"], "holm_m": int(c["holm_m"]),
           "n_base": c["n_base"], "n_h": c["n_h"], "alpha": alpha,
           "paper_steps_pct": paper[0], "paper_final_pct": paper[1]}
    for short, key, p in (("steps", "d_steps_pct", paper[0]), ("final", "d_final_pct", paper[1])):
        nb, nh = int(c[f"n_base_{short}"]), int(c[f"n_h_{short}"])
        sd_b, sd_h = _sd(c[f"base_{short}_se"], nb), _sd(c[f"h_{short}_se"], nh)
        base = c[f"base_{short}_mean"]
        lo, hi = c[f"d_{short}_lo"], c[f"d_{short}_hi"]
        row.update({f"d_{short}_pct": c[key], f"d_{short}_lo": lo, f"d_{short}_hi": hi,
                    f"holm_p_{short}": c[f"holm_p_{short}"],
                    f"verdict_{short}": verdict(lo, hi, c[f"holm_p_{short}"], p),
                    f"detectable_{short}_pct": _pct(detectable(sd_b, sd_h, nb, nh, alpha), base),
                    f"power_{short}_at_paper": welch_power(p / 100 * abs(base), sd_b, sd_h, nb, nh, alpha)
                    if math.isfinite(p) else float("nan")})
    fb, fh = np.asarray(first_b, dtype=float), np.asarray(first_h, dtype=float)
    lo, hi = st.bootstrap_ci(_reduction, fb, fh, n_resamples=n_boot)
    row.update({"d_first_pct": float(_reduction(fb, fh)) if len(fb) and len(fh) else float("nan"),
                "d_first_lo": lo, "d_first_hi": hi, "p_welch_first": st.welch_p(fb, fh),
                "verdict_first": verdict(lo, hi, None, paper[0])})
    return row


COLS = ["task", "pair", "family", "holm_m", "n_base", "n_h", "alpha",
        "d_steps_pct", "d_steps_lo", "d_steps_hi", "holm_p_steps", "paper_steps_pct", "verdict_steps",
        "detectable_steps_pct", "power_steps_at_paper",
        "d_first_pct", "d_first_lo", "d_first_hi", "p_welch_first", "verdict_first",
        "d_final_pct", "d_final_lo", "d_final_hi", "holm_p_final", "paper_final_pct", "verdict_final",
        "detectable_final_pct", "power_final_at_paper"]


NOT_RECORDED = "not recorded"


def cpu_kinds(base_kinds: Sequence[str], h_kinds: Sequence[str]) -> str:
    """Which kind of CPU the two arms ran on: one kind, 'base X; H Y' when they differ, or 'not
    recorded' where a run predates the field (config.json's machine.cpu_capability)."""
    kb, kh = sorted(set(base_kinds)), sorted(set(h_kinds))
    if NOT_RECORDED in kb + kh:
        return NOT_RECORDED if {NOT_RECORDED} >= set(kb + kh) else "partly " + NOT_RECORDED
    if kb == kh:
        return ", ".join(kb)
    return f"base {', '.join(kb)}; H {', '.join(kh)}"


def rows(comparisons: Iterable[dict], per_run: Sequence[dict], paper_of, n_boot: int = st.N_BOOT) -> list[dict]:
    """One verdict row per pair comparison.

    ``per_run`` are the report's per-run rows (with ``steps_first_eval`` and ``cpu_kind``);
    ``paper_of(c)`` gives the paper's (Δsteps%, Δfinal%) for comparison ``c``."""
    out = []
    for c in comparisons:
        arm = {m: [r for r in per_run if r["task"] == c["task"] and r["method"] == m] for m in (c["base"], c["method"])}
        first = {m: [r["steps_first_eval"] for r in rs if math.isfinite(r["steps_first_eval"])] for m, rs in arm.items()}
        row = pair_row(c, first[c["base"]], first[c["method"]], paper_of(c), n_boot)
        row["cpu"] = cpu_kinds([r["cpu_kind"] for r in arm[c["base"]]], [r["cpu_kind"] for r in arm[c["method"]]])
        out.append(row)
    return out


def _f(v: float, d: int = 1) -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.{d}f}"


def _ci(r: dict, key: str) -> str:
    return f"{_f(r[f'd_{key}_pct'])} [{_f(r[f'd_{key}_lo'])}, {_f(r[f'd_{key}_hi'])}]"


MD_HEAD = ["Task", "Pair", "n", "ΔSteps80 % [95% CI]", "adj p", "paper", "verdict", "detectable %",
           "power at paper", "first evaluation: Δ % [95% CI]", "verdict ", "ΔFinal % [95% CI]", "adj p ", "paper ",
           "verdict  ", "detectable % ", "power at paper ", "CPU"]


def markdown_row(r: dict) -> dict:
    return dict(zip(MD_HEAD, [
        r["task"], r["pair"], f"{r['n_base']}/{r['n_h']}", _ci(r, "steps"), _f(r["holm_p_steps"], 3),
        _f(r["paper_steps_pct"]), r["verdict_steps"], _f(r["detectable_steps_pct"]), _f(r["power_steps_at_paper"], 2),
        _ci(r, "first"), r["verdict_first"], _ci(r, "final"), _f(r["holm_p_final"], 3), _f(r["paper_final_pct"]),
        r["verdict_final"], _f(r["detectable_final_pct"]), _f(r["power_final_at_paper"], 2), r["cpu"]]))


CAPTION = ("What each pair can say about the paper. Verdict: shown = the 95% CI excludes 0 and the Holm-adjusted "
           "p < 0.05; consistent with = the paper's figure (its pair, its larger task, or its domain or overall "
           "median, as in table_vs_paper) lies inside the CI; refuted = outside it, at this budget. Detectable: "
           "the smallest change, in % of the base mean, that the Welch test at the family's 0.05/m detects with "
           "80% power given these seeds and spreads; power at paper: that test's power against the paper's "
           "figure. First evaluation: steps-to-80% read at the first evaluation at or above the mark, without "
           "interpolation (its verdict from the CI alone). CPU: the vector instructions of the runs' CPUs, "
           "'not recorded' for runs made before config.json held them (protocol/verdicts.py)")


def table(w, pairs: Sequence[dict], per_run: Sequence[dict], n_boot: int = st.N_BOOT) -> None:
    """``table_verdicts.csv`` / ``.md`` in the report folder (``w``, protocol/tables.py's Writer)."""
    from protocol.paper_numbers import paper_figure

    def paper_of(c):
        deltas = paper_figure(c["task"], c["pair"], c["domain"])[1]
        return deltas[0], deltas[1]

    out = rows(sorted(pairs, key=lambda c: (c["task"], c["pair"])), per_run, paper_of, n_boot)
    w.table("table_verdicts", [{**r, **markdown_row(r)} for r in out], COLS + ["cpu"], CAPTION, md_cols=MD_HEAD)
