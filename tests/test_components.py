"""protocol/components.py: the four sub-scores' correlations and clip shares from an audit trail."""
from __future__ import annotations

import json

import numpy as np
import pytest

from protocol import components as cp


def _audit(path, h: np.ndarray, betas, weights=(0.1, 0.2, 0.3, 0.4), branch="sample", extra=()):
    lines = [{"kind": "header", "components": list(cp.NAMES), "weights": list(weights)}]
    for row, beta in zip(h, betas):
        lines.append({"kind": "decision", "branch": branch, "beta": beta,
                      "components": {k: beta * w * v for k, w, v in zip(cp.NAMES, weights, row)}})
        lines.append({"kind": "reward", "shaped": 0.0})
    lines += list(extra)
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def test_terms_are_read_back_and_only_from_decisions_with_the_chosen_actions_terms(tmp_path):
    rs = np.random.RandomState(0)
    h = np.clip(rs.normal(size=(50, 4)), -1, 1)
    betas = np.linspace(0.6, 0.0, 50)                       # the last one at beta 0 is left out
    greedy = {"kind": "decision", "branch": "greedy", "beta": 0.6, "components": dict.fromkeys(cp.NAMES, 9.0)}
    terms = cp.read_terms(_audit(tmp_path / "a.jsonl", h, betas, extra=[greedy]))
    assert terms.shape == (49, 4)
    np.testing.assert_allclose(terms, h[:49], rtol=1e-12, atol=1e-12)


def test_summary_gives_the_correlations_and_the_clip_shares():
    rs = np.random.RandomState(1)
    a = rs.normal(size=400)
    h = np.clip(np.stack([a, -a + 0.1 * rs.normal(size=400), rs.normal(size=400), np.full(400, 1.0)], 1), -1, 1)
    s = cp.summary(h)
    assert s["decisions"] == 400
    assert s["r_sama_dana"] == pytest.approx(np.corrcoef(h[:, 0], h[:, 1])[0, 1])
    assert s["r_sama_dana"] < -0.9
    assert np.isnan(s["r_sama_danda"])                       # a constant term has no correlation
    assert s["clip_danda"] == 1.0
    assert s["clip_sama"] == pytest.approx(np.mean(np.abs(h[:, 0]) >= 1 - 1e-9))
    notes = cp.warnings([{"task": "T", "method": "h-ppo", **s}])
    assert len(notes) == 1 and "sama and dana" in notes[0]


def test_a_zero_weight_term_is_not_read():
    h = np.ones((5, 4)) * 0.5
    terms = cp.summary(np.where(np.arange(4) == 2, np.nan, h))
    assert np.isnan(terms["clip_bheda"]) and np.isnan(terms["r_sama_bheda"])


def test_the_unseen_share_counts_the_decisions_on_never_visited_slots(tmp_path):
    rs = np.random.RandomState(2)
    h = np.clip(rs.normal(size=(8, 4)), -1, 1)
    path = _audit(tmp_path / "a.jsonl", h, [0.6] * 8)
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    counts = iter([0, 3, 0, 1, 7, 0, 2, 5])
    for rec in lines:
        if rec["kind"] == "decision":
            rec["count"] = next(counts)
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    terms, seen = cp.read_decisions(path)
    assert seen.tolist() == [0, 3, 0, 1, 7, 0, 2, 5]
    assert cp.summary(terms, seen)["unseen"] == pytest.approx(3 / 8)
    old = cp.read_decisions(_audit(tmp_path / "old.jsonl", h, [0.6] * 8))        # written before the field
    assert np.isnan(old[1]).all() and np.isnan(cp.summary(*old)["unseen"])
