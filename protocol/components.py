"""Are the four named sub-scores four signals? The report's component table, from the audit trails.

The prior's explanation names four reasons for each decision (sama, dana, bheda, danda: Sec.
III-A, III-D). It informs a reader only if the four terms say different things. For every
(task, H-variant) whose runs kept an audit trail (``audit.jsonl``, runkeeper/audit.py), this reads
the decisions drawn with beta_t > 0 (the sampled, exploratory and SIR-picked ones: their
``components`` are the chosen action's beta_t w_k h_hat_k(s, a), so h_hat_k = component / (beta_t w_k))
and gives, over those decisions:

- the correlation (Pearson) of each pair of clipped z-scores h_hat_k, n/a where a term is constant;
- the share of each term sitting on the clip (|h_hat_k| = 1);
- the share of decisions whose chosen (s, a) slot of the hashed memory had never been visited
  (the record's ``count`` is 0), "not recorded" for audit trails written before records had it;
- the number of decisions read.

A pair of terms correlating above ``MERGED`` (in absolute value) is named in a warning of report.md:
there, two of the four named reasons are one signal. DQN's greedy decisions are left out: their
record explains the margin over the runner-up (differences of h_hat), not the chosen action's terms.
"""
from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

NAMES = ("sama", "dana", "bheda", "danda")
BRANCHES = ("sample", "explore", "sir")        # the chosen action's own terms
MERGED = 0.8
CLIP_TOL = 1e-9


def read_terms(audit: Path) -> np.ndarray:
    """The decisions' h_hat (rows) of one audit trail, over the terms of NAMES (columns)."""
    return read_decisions(audit)[0]


def read_decisions(audit: Path) -> tuple[np.ndarray, np.ndarray]:
    """(h_hat ``[n, 4]``, the chosen slot's visit count ``[n]``, NaN where not recorded) of the
    decisions of one audit trail that this table reads."""
    header, rows, counts = None, [], []
    with open(audit) as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:        # a killed writer's half-written last line
                continue
            if rec.get("kind") == "header":
                header = rec
            elif rec.get("kind") == "decision" and rec.get("branch") in BRANCHES and rec.get("beta", 0) > 0:
                if header is None:
                    raise ValueError(f"{audit}: a decision before the header")
                w = dict(zip(header["components"], header["weights"]))
                rows.append([rec["components"][k] / (rec["beta"] * w[k]) if w.get(k, 0) > 0 else math.nan
                             for k in NAMES])
                counts.append(rec.get("count", math.nan))
    return np.array(rows, dtype=np.float64).reshape(-1, len(NAMES)), np.array(counts, dtype=np.float64)


def summary(terms: np.ndarray, counts: np.ndarray | None = None) -> dict:
    """Correlations, clip shares, the unvisited share and the number of decisions for one (task,
    method)'s decisions; ``counts`` are their slots' visit counts (NaN: not recorded)."""
    out: dict = {"decisions": int(len(terms))}
    recorded = np.asarray([] if counts is None else counts, dtype=np.float64)
    recorded = recorded[np.isfinite(recorded)]
    out["unseen"] = float(np.mean(recorded == 0)) if len(recorded) else math.nan
    for i, k in enumerate(NAMES):
        col = terms[:, i]
        ok = np.isfinite(col)
        out[f"clip_{k}"] = float(np.mean(np.abs(col[ok]) >= 1 - CLIP_TOL)) if ok.any() else math.nan
    for (i, a), (j, b) in itertools.combinations(enumerate(NAMES), 2):
        x, y = terms[:, i], terms[:, j]
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        out[f"r_{a}_{b}"] = (float(np.corrcoef(x, y)[0, 1]) if len(x) > 2 and x.std() > 0 and y.std() > 0
                             else math.nan)
    return out


PAIRS = [f"r_{a}_{b}" for a, b in itertools.combinations(NAMES, 2)]
COLS = ["task", "method", "runs", "decisions"] + PAIRS + [f"clip_{k}" for k in NAMES] + ["unseen"]


def rows(groups: dict) -> list[dict]:
    """One row per (task, method) of ``groups`` (report.py's (task, method) -> runs) with audit trails."""
    out = []
    for (task, method), runs in groups.items():
        audits = [Path(r.path) / "audit.jsonl" for r in runs if (Path(r.path) / "audit.jsonl").is_file()]
        if not audits:
            continue
        read = [read_decisions(a) for a in audits]
        terms = np.concatenate([t for t, _ in read])
        if len(terms) == 0:
            continue
        out.append({"task": task, "method": method, "runs": len(audits),
                    **summary(terms, np.concatenate([c for _, c in read]))})
    return out


def warnings(table: Sequence[dict]) -> list[str]:
    notes = []
    for r in table:
        for col in PAIRS:
            if math.isfinite(r[col]) and abs(r[col]) > MERGED:
                a, b = col[2:].split("_")
                notes.append(f"{r['task']} {r['method']}: the sub-scores {a} and {b} correlate at {r[col]:+.2f} over "
                             f"{r['decisions']} audited decisions (|r| > {MERGED}): two of the four named reasons are "
                             "one signal there")
    return notes


CAPTION = ("Are the four sub-scores four signals? Over the audited decisions with beta_t > 0 (sampled, "
           "exploratory and SIR picks), the correlation of each pair of clipped z-scores h_hat_k of the chosen "
           "action, the share of each on the clip at ±1, and the share of decisions whose chosen (s, a) slot the "
           "memory had never visited (unseen; not recorded in audit trails older than the count field) "
           "(protocol/components.py)")


def table(w, groups: dict) -> tuple[list[dict], list[str]]:
    """``table_components.csv`` / ``.md`` in the report folder; returns (its rows, the warnings)."""
    out = rows(groups)
    if out:
        shown = [{**r, "unseen": "not recorded" if not math.isfinite(r["unseen"]) else r["unseen"]} for r in out]
        w.table("table_components", shown, COLS, CAPTION, digits={c: 2 for c in COLS})
    return out, warnings(out)


def figure(out_dir: Path, table_rows: Sequence[dict]) -> list:
    """fig7_components: one 4 x 4 correlation matrix per (task, method), as PDF and PNG with its caption
    (protocol/figures.py's ``Drawn``)."""
    if not table_rows:
        return []
    from protocol import figures
    with figures.print_style():
        import matplotlib.pyplot as plt
        n = len(table_rows)
        cols = min(n, 3)
        nrows = -(-n // cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(3.1 * cols + 0.9, 3.0 * nrows), squeeze=False,
                                 constrained_layout=True)
        for k, ax in enumerate(axes.flat):
            if k >= n:
                ax.set_axis_off()
                continue
            r = table_rows[k]
            m = np.eye(len(NAMES))
            for (i, a), (j, b) in itertools.combinations(enumerate(NAMES), 2):
                m[i, j] = m[j, i] = r[f"r_{a}_{b}"]
            im = ax.imshow(m, vmin=-1, vmax=1, cmap="RdBu_r")
            ax.set_xticks(range(len(NAMES)), NAMES, rotation=45)
            ax.set_yticks(range(len(NAMES)), NAMES if k % cols == 0 else [])
            ax.set_title(f"{r['task']} {r['method']}")
            for i, j in itertools.product(range(len(NAMES)), repeat=2):
                if i != j:
                    dark = math.isfinite(m[i, j]) and abs(m[i, j]) > 0.6
                    ax.text(j, i, "n/a" if not math.isfinite(m[i, j]) else f"{m[i, j]:.2f}", ha="center",
                            va="center", fontsize=figures.MIN_PT, color="white" if dark else "black")
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8)
        path = Path(out_dir) / "fig7_components.png"
        figures._save_fig(fig, path)
        plt.close(fig)
    caption = ("Fig. 7: are the four sub-scores four signals? Each panel is one (task, H-variant): the Pearson r of "
               "each pair of the chosen action's clipped z-scores h_hat_k over its audited decisions with beta_t > 0 "
               f"(sampled, exploratory and SIR picks; {figures.seeds_text(r['runs'] for r in table_rows)} with an "
               "audit trail, the decisions counted in table_components), n/a where a term is constant; a "
               "description, no test.")
    return [figures._drawn(path, caption)]
