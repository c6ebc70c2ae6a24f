"""The traced episodes (runkeeper/audit.py, trace.jsonl) and the page ``run.py --explain RUN_DIR --html``
draws from them (runkeeper/explain_view.py): whole episodes, exact distributions and decompositions,
frames that decode, a page that carries the same numbers -- parsed with html.parser, and loaded in a
real headless browser where Playwright and Debian's chromium are installed."""
import base64
import csv
import json
import math
import shutil
import struct
from html.parser import HTMLParser

import pytest

import run
from runkeeper.audit import TRACE_AT, TRACE_FILE, check_record
from runkeeper.explain_view import read_trace, render_html

PPO_TINY = ["--num-envs", "2", "--steps-per-update", "64", "--minibatch-size", "32", "--update-epochs", "2"]


def _train(out, algo, env, steps, *extra):
    argv = ["--algo", algo, "--env", env, *PPO_TINY, "--total-steps", str(steps), "--eval-every", str(steps),
            "--eval-episodes", "1", "--out", str(out), "--quiet", "--checkpoint-every", "0", *extra]
    assert run.main(argv) == 0
    return out / env / algo / "seed0"


@pytest.fixture(scope="module")
def doorkey(tmp_path_factory):
    """A real (short) H-PPO run on MiniGrid-DoorKey-5x5."""
    return _train(tmp_path_factory.mktemp("doorkey"), "h-ppo", "MiniGrid-DoorKey-5x5", 512)


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("cartpole"), "h-ppo", "CartPole-v1", 512)


def _png_size(b64: str) -> tuple[int, int]:
    data = base64.b64decode(b64)
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_the_trace_follows_whole_episodes_of_sub_env_0(cartpole):
    header, episodes = read_trace(cartpole)
    assert header["task"] == "CartPole-v1" and header["trace_at"] == list(TRACE_AT)
    assert sorted(episodes) == [0, 1, 2]
    returns = {(int(r["step"]), float(r["episode_return"])) for r in csv.DictReader(open(cartpole / "train.csv"))
               if r["episode_return"]}
    for k, recs in episodes.items():
        decisions = [r for r in recs if r["kind"] == "decision"]
        rewards = [r for r in recs if r["kind"] == "reward"]
        steps = [r["step"] for r in decisions]
        assert [r["t"] for r in decisions] == list(range(len(decisions)))
        assert steps == list(range(steps[0], steps[0] + 2 * len(steps), 2))      # every step of sub-env 0
        assert [r["step"] for r in rewards] == steps                            # one reward per decision
        # it starts at the first episode boundary of sub-env 0 (2 envs: the step before) past its point
        assert steps[0] - 2 >= TRACE_AT[k] * 512 or k == 0
        if k < 2:
            # a whole episode: it ends terminated, and its return is a train.csv row at that step
            assert rewards[-1]["terminated"] and not any(r["terminated"] for r in rewards[:-1])
            assert (steps[-1], float(len(rewards))) in returns


def test_traced_decisions_carry_exact_distributions_and_a_frame(cartpole):
    _, episodes = read_trace(cartpole)
    for rec in (r for recs in episodes.values() for r in recs if r["kind"] == "decision"):
        assert check_record(rec)
        assert math.fsum(rec["pi"]) == pytest.approx(1, abs=1e-12) and math.fsum(rec["pi_prior"]) == pytest.approx(1, abs=1e-12)
        a = rec["action"]
        assert rec["pi"][a] == pytest.approx(rec["p_base"], abs=1e-12)
        assert math.log(rec["pi_prior"][a] / rec["pi"][a]) == pytest.approx(rec["log_odds"], abs=1e-9)
        assert _png_size(rec["frame"]) == (600, 400)                         # CartPole's render, w x h


class Page(HTMLParser):
    """The numbers a page shows, read back from its tags."""

    def __init__(self):
        super().__init__()
        self.sections, self.images, self.title = [], [], ""
        self._in_title = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "title":
            self._in_title = True
        if tag == "section":
            self.sections.append({"step": int(a["data-step"]), "action": int(a["data-action"]),
                                  "branch": a["data-branch"], "pi": {}, "components": {}, "predicates": {}, "img": None})
        if not self.sections:
            return
        s = self.sections[-1]
        if tag == "img":
            s["img"] = a["src"]
            self.images.append(a["src"])
        if tag == "tr" and "data-pi" in a:
            s["pi"][int(a["data-action"])] = (float(a["data-pi"]), float(a["data-pi-prior"]))
        if tag == "tr" and "data-q" in a:
            s["pi"][int(a["data-action"])] = (float(a["data-q"]), float(a["data-score"]))
        if tag == "tr" and "data-component" in a:
            s["components"][a["data-component"]] = float(a["data-value"])
        if tag == "tr" and "data-predicate" in a:
            s["predicates"][a["data-predicate"]] = float(a["data-value"])

    def handle_endtag(self, tag):
        self._in_title = self._in_title and tag != "title"

    def handle_data(self, data):
        if self._in_title:
            self.title += data


def test_explain_html_from_a_real_hppo_doorkey_run(doorkey, capsys):
    assert run.main(["--explain", str(doorkey), "--html", "--episode", "0"]) == 0
    out = capsys.readouterr().out
    page_path = doorkey / "explain.html"
    assert f"wrote {page_path}: traced episode 0" in out
    text = page_path.read_text()
    assert "http://" not in text and "https://" not in text and "<script" not in text   # self-contained
    page = Page()
    page.feed(text)
    header, episodes = read_trace(doorkey)
    decisions = [r for r in episodes[0] if r["kind"] == "decision"]
    rewards = {r["step"]: r for r in episodes[0] if r["kind"] == "reward"}
    assert page.title == "h-ppo on MiniGrid-DoorKey-5x5, seed 0: traced episode 0"
    assert len(page.sections) == len(decisions) > 10
    names = header["action_names"]
    assert len(names) == 7 and "pickup" in names
    for sec, rec in zip(page.sections, decisions):
        assert (sec["step"], sec["action"], sec["branch"]) == (rec["step"], rec["action"], "sample")
        # pi and pi' as bars for each of the 7 actions, the numbers of the trace
        assert sorted(sec["pi"]) == list(range(7))
        assert [sec["pi"][i] for i in range(7)] == list(zip(rec["pi"], rec["pi_prior"]))
        # the named terms of Sec. III-D, and their identity read off the page
        assert sec["components"] == rec["components"]
        a = rec["action"]
        assert sum(sec["components"].values()) - rec["log_z"] == pytest.approx(
            math.log(sec["pi"][a][1] / sec["pi"][a][0]), abs=1e-9)
        # each predicate's increment of the shaped reward (Fig. 1b), summing to r' - r
        rew = rewards[rec["step"]]
        assert set(sec["predicates"]) == {"has_key", "door_unlocked", "progress"}
        assert sum(sec["predicates"].values()) == pytest.approx(rew["shaped"] - rew["reward"], abs=1e-12)
        # the frame of the state, the env's own render of the 5x5 grid (32-pixel tiles)
        assert sec["img"].startswith("data:image/png;base64,")
        assert _png_size(sec["img"].split(",", 1)[1]) == (160, 160)


def test_explain_html_refuses_what_it_cannot_show(doorkey, tmp_path, capsys):
    for argv, message in (([str(doorkey), "--html", "--episode", "9"], "--episode: no traced episode 9"),
                          ([str(tmp_path), "--html"], f"{tmp_path / TRACE_FILE} does not exist"),
                          ([str(doorkey), "--episode", "0"], "--episode/--html-out: only with --html")):
        with pytest.raises(SystemExit) as exc:
            run.main(["--explain", *argv])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err


def test_a_greedy_dqn_decision_is_drawn_with_q_and_its_margin(tmp_path):
    """DQN's argmax branch has no distribution to draw: the page shows Q and Q + beta HP."""
    rec = {"kind": "decision", "branch": "greedy", "step": 4, "state": "a", "action": 1, "beta": 0.5, "runner_up": 0,
           "margin": 0.15, "q_margin": -0.1, "q_choice": 0,
           "components": {"sama": 0.2, "dana": 0.05, "bheda": 0.0, "danda": 0.0},
           "q": [1.0, 0.9], "score": [1.0, 1.15], "episode": 0, "t": 0, "frame": None}
    header = {"kind": "header", "action_names": ["left", "right"], "task": "T", "algo": "h-dqn", "seed": 0}
    (tmp_path / TRACE_FILE).write_text(json.dumps(header) + "\n" + json.dumps(rec) + "\n")
    text, episode, n = render_html(tmp_path)
    page = Page()
    page.feed(text)
    (sec,) = page.sections
    assert (episode, n, sec["branch"]) == (0, 1, "greedy") and sec["pi"] == {0: (1.0, 1.0), 1: (0.9, 1.15)}
    assert "the prior changed the choice" in text and "no frame" in text and sec["img"] is None


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_the_page_loads_in_a_headless_browser(doorkey):
    sync_api = pytest.importorskip("playwright.sync_api")
    page_path = doorkey / "browser.html"
    run.main(["--explain", str(doorkey), "--html", "--episode", "0", "--html-out", str(page_path)])
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.goto(page_path.as_uri())
            n = page.locator("section.step").count()
            widths = page.evaluate("Array.from(document.images).map(i => i.complete ? i.naturalWidth : -1)")
            bars = page.evaluate("Array.from(document.querySelectorAll('tr[data-pi] .b.pp'))"
                                 ".map(b => b.getBoundingClientRect().width)")
        finally:
            browser.close()
    _, episodes = read_trace(doorkey)
    assert n == len([r for r in episodes[0] if r["kind"] == "decision"])
    assert widths and set(widths) == {160}                      # every frame decoded by the browser
    assert len(bars) == 7 * n and max(bars) > 0                 # pi' drawn for every action
