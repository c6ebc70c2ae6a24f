"""The explain page in a real browser: Debian's headless chromium loads the page of a short fixed-seed
H-PPO run (runkeeper/explain_view.py), draws it -- a screenshot that is not blank and shows the
overview's chart colours -- and holds in its DOM the overview's SVG, one section per traced decision,
each with its ``<details>`` of every action's terms, and the links to the other episodes' pages.

Skipped, saying so, where no ``chromium`` is installed (``.ci/run`` installs Debian's package)."""
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest

import run
from runkeeper.explain_view import PRED_COLOURS, SUB_COLOURS, read_trace

PPO_TINY = ["--num-envs", "2", "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "2"]


@pytest.fixture(scope="module")
def chromium():
    path = shutil.which("chromium")
    if path is None:
        pytest.skip("no chromium on PATH (apt-get install -y chromium): the explain page is not loaded in a browser")
    return path


class Dom(HTMLParser):
    """What the browser's DOM holds: the overview, the decisions, their details, the episode links."""

    def __init__(self):
        super().__init__()
        self.svg, self.charts, self.segs, self.sections, self.details, self.episode_links = 0, [], 0, [], [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "svg" and a.get("class") == "overview":
            self.svg += 1
        if tag == "g" and "data-chart" in a:
            self.charts.append(a["data-chart"])
        if tag == "rect" and a.get("class") == "seg":
            self.segs += 1
        if tag == "section" and a.get("class") == "step":
            self.sections.append(int(a["data-step"]))
        if tag == "details" and a.get("class") == "terms":
            self.details.append(int(a["data-t"]))
        if tag == "a" and "data-episode" in a:
            self.episode_links.append((int(a["data-episode"]), a["href"]))


def test_the_explain_page_loads_and_draws_in_headless_chromium(chromium, tmp_path):
    argv = ["--algo", "h-ppo", "--env", "CartPole-v1", *PPO_TINY, "--total-steps", "128", "--eval-every", "128",
            "--eval-episodes", "1", "--out", str(tmp_path / "runs"), "--quiet", "--checkpoint-every", "0", "--seed", "3"]
    assert run.main(argv) == 0
    folder = tmp_path / "runs" / "CartPole-v1" / "h-ppo" / "seed3"
    assert run.main(["--explain", str(folder), "--html"]) == 0
    page = folder / "explain.html"
    shot = tmp_path / "shot.png"
    proc = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1200,2000",
                           "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # the DOM the browser built: the overview's two charts, every traced decision of the default episode
    dom = Dom()
    dom.feed(proc.stdout)
    header, episodes = read_trace(folder)
    decisions = [r for r in episodes[0] if r["kind"] == "decision"]
    assert dom.svg == 1 and dom.charts == ["prior", "shaping"] and dom.segs > 0
    assert dom.sections == [r["step"] for r in decisions] and len(decisions) > 5
    assert dom.details == [r["t"] for r in decisions]
    assert sorted(set(dom.episode_links)) == [(k, f"explain-ep{k}.html") for k in sorted(episodes) if k != 0]
    assert all((folder / href).is_file() for _, href in dom.episode_links)
    # the screenshot: drawn, not blank, with the legend's colour of every sub-score and predicate
    import matplotlib.image
    img = (matplotlib.image.imread(shot)[..., :3] * 255).round().astype(int)
    assert img.shape[:2] == (2000, 1200)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    colours = [*(SUB_COLOURS[k] for k in header["components"]), *PRED_COLOURS[:len(header["predicates"])]]
    for colour in colours:
        rgb = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
        assert (np.abs(img - rgb).max(-1) <= 3).sum() >= 100, colour       # at least its 12 x 12 swatch
