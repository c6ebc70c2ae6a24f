"""The report's figures for print (protocol/figures.py, components.figure): every figure as a PDF and
a 300-dpi PNG, the same bytes from two builds, no font under 8 pt, no caption inside a figure (each
caption is in report.md beside a link to the PDF), and no test or band drawn over one seed."""
from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from protocol import figures, report
from test_endpoints import write_run
from test_report import STEPS, curve

NB = 200


def make_runs(root: Path, seeds) -> None:
    """One task, a pair, a beta ablation and an audit trail per H-variant seed: every kind of figure."""
    for s in seeds:
        write_run(root, "T", "ppo", s, STEPS, curve(0, 100, 2, s))
        write_run(root, "T", "h-ppo", s, STEPS, curve(0, 110, 5, s + 50))
        write_run(root, "T", "h-ppo", s, STEPS, curve(0, 105, 4, s + 70), tag="beta0.5")
        rng = np.random.default_rng(s)
        names = ["sama", "dana", "bheda", "danda"]
        lines = [{"kind": "header", "components": names, "weights": [1.0, 1.0, 1.0, 1.0], "action_names": ["L", "R"],
                  "predicates": ["upright", "centred"]}]
        for step in range(0, 100_000, 2_000):
            c = rng.normal(0, 0.1, 4)
            lines.append({"kind": "decision", "step": step, "action": int(rng.integers(2)), "branch": "sample",
                          "beta": 0.5, "log_odds": float(c.sum()), "components": dict(zip(names, c.tolist()))})
            lines.append({"kind": "reward", "step": step, "increments": {"upright": 0.02 + 0.001 * rng.normal(),
                                                                         "centred": -0.01 + 0.001 * rng.normal()}})
        (root / "T" / "h-ppo" / f"seed{s}" / "audit.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")


def build_and_look(root: Path, out: Path) -> dict:
    """Build the report; for each figure saved: its visible texts' sizes, its suptitle, its Fig. 1b dots, its bands."""
    from matplotlib.collections import PolyCollection
    from matplotlib.text import Text
    seen, save = {}, figures._save_fig

    def look(fig, path):
        save(fig, path)                                  # drawn: tick labels exist now
        texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
        seen[Path(path).stem] = {
            "sizes": [(t.get_fontsize(), t.get_text()) for t in texts], "suptitle": fig.get_suptitle(),
            "dots": sum(1 for ax in fig.axes for ln in ax.lines
                        if ln.get_marker() == "o" and ln.get_linestyle() == "None"),
            "bands": sum(1 for ax in fig.axes for c in ax.collections if isinstance(c, PolyCollection))}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(figures, "_save_fig", look)
        report.build(root, out, n_boot=NB)
    return seen


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs6")
    make_runs(root, range(6))                            # 6 seeds: the smallest Wilcoxon p is 2/64 < 0.05
    return root, build_and_look(root, root.parent / "r1"), root.parent / "r1", root.parent / "r2"


def _dpi(png: bytes) -> float:
    pos = 8
    while pos < len(png):
        n, kind = struct.unpack(">I4s", png[pos:pos + 8])
        if kind == b"pHYs":
            x, y, unit = struct.unpack(">IIB", png[pos + 8:pos + 17])
            assert unit == 1 and x == y                  # pixels per metre
            return x * 0.0254
        pos += 12 + n
    return float("nan")


def test_every_figure_is_a_pdf_and_a_300_dpi_png_without_stamps(six):
    _, seen, out, _ = six
    stems = sorted(seen)
    assert {"fig1a_logodds_T_h-ppo", "fig1b_phi_T_h-ppo", "fig2_curves_T", "fig3_ablation_T_h-ppo",
            "fig4_steps_reduction", "fig5_iqm_curves", "fig6_performance_profiles", "fig7_components"} <= set(stems)
    assert sorted(p.stem for p in out.glob("*.png")) == sorted(p.stem for p in out.glob("*.pdf")) == stems
    for stem in stems:
        png, pdf = (out / f"{stem}.png").read_bytes(), (out / f"{stem}.pdf").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and round(_dpi(png)) == figures.DPI == 300
        assert b"Software" not in png
        assert pdf[:5] == b"%PDF-" and b"/CreationDate" not in pdf and b"/Producer" not in pdf
    assert not list(out.glob(".*.tmp"))                  # atomic writes leave no temporary files


def test_two_builds_give_the_same_bytes(six):
    root, _, out, again = six
    report.build(root, again, n_boot=NB)
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(p.name for p in again.iterdir())
    for name in names:
        if name != "report.md":                          # report.md names its runs folder, the same here
            assert (out / name).read_bytes() == (again / name).read_bytes(), name


def test_no_font_under_8_pt_and_no_suptitle(six):
    _, seen, _, _ = six
    for stem, s in seen.items():
        small = [(size, text) for size, text in s["sizes"] if size < figures.MIN_PT]
        assert not small, (stem, small)
        assert s["suptitle"] == "", stem
        assert len(s["sizes"]) > 5, stem                 # the texts were found


def test_each_caption_is_in_report_md_with_its_pdf(six):
    _, seen, out, _ = six
    md = (out / "report.md").read_text()
    section = md.split("### Figures", 1)[1]
    for stem in seen:
        m = re.search(rf"!\[{re.escape(stem)}\]\({re.escape(stem)}\.png\)\n\n(.+) \[PDF\]\({re.escape(stem)}\.pdf\)\n",
                      section)
        assert m and len(m.group(1)) > 80, stem
    assert section.count("[PDF](") == len(seen)


def test_six_seeds_draw_the_wilcoxon_dots_and_the_bands(six):
    _, seen, _, _ = six
    assert seen["fig1b_phi_T_h-ppo"]["dots"] == 2 * 5    # both predicates, every phase, far from 0
    assert seen["fig2_curves_T"]["bands"] == 2


def test_one_seed_draws_no_test_and_no_band(tmp_path):
    make_runs(tmp_path / "runs", [0])
    seen = build_and_look(tmp_path / "runs", tmp_path / "r")
    assert seen["fig1b_phi_T_h-ppo"]["dots"] == 0
    assert seen["fig2_curves_T"]["bands"] == 0
    md = (tmp_path / "r" / "report.md").read_text()
    texts = [t for s in seen.values() for _, t in s["sizes"]]
    assert not [t for t in texts + [md] if re.search(r"\b1 seeds\b", t)]


def test_seed_counts_read_in_the_singular_and_plural():
    assert figures.seeds_text([1]) == "1 seed" and figures.seeds_text([10, 10]) == "10 seeds"
    assert figures.seeds_text([3, 10, 5]) == "3-10 seeds"
