"""The traced episodes (runkeeper/audit.py, trace.jsonl) and the page ``run.py --explain RUN_DIR --html``
draws from them (runkeeper/explain_view.py): whole episodes, exact distributions and decompositions,
frames that decode, pages that carry the same numbers -- parsed with html.parser: the overview's
SVG charts, the links to each decision and between the episodes' pages, every action's terms, the
default episode (tests/test_explain_browser.py loads the pages in a real headless browser)."""
import base64
import csv
import json
import math
import struct
from html.parser import HTMLParser

import pytest

import run
from runkeeper.audit import TRACE_AT, TRACE_FILE, check_record
from runkeeper.explain_view import read_trace, render_html, write_html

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
        self.svgs, self.segs, self.lines, self.swatches = 0, [], [], []     # the overview's charts
        self.links, self.ids, self.episode_links = [], set(), []            # href="#..." / id=... / other pages
        self._in_title = self._in_svg_title = False
        self._chart = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "title":
            self._in_title = not self.svgs
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "a" and a.get("href", "").startswith("#"):
            self.links.append(a["href"][1:])
        elif tag == "a" and "data-episode" in a:
            self.episode_links.append((a.get("rel"), int(a["data-episode"]), a["href"]))
        if tag == "svg":
            self.svgs += 1
        if tag == "g" and "data-chart" in a:
            self._chart = a["data-chart"]
        if tag == "rect" and a.get("class") == "seg":
            self.segs.append((self._chart, int(a["data-t"]), a["data-name"], float(a["data-value"]),
                              float(a["y"]), float(a["height"])))
        if tag == "rect" and a.get("class") == "swatch":
            self.swatches.append((self._chart, a["data-name"], a["fill"]))
        if tag == "polyline":
            self.lines.append((self._chart, a["data-name"], [tuple(map(float, p.split(","))) for p in a["points"].split()]))
        if tag == "line" and a.get("class") == "zero":
            self.lines.append((self._chart, "zero", [(float(a["x1"]), float(a["y1"]))]))
        if tag == "section" and a.get("class") == "step":
            self.sections.append({"step": int(a["data-step"]), "action": int(a["data-action"]), "t": int(a["data-t"]),
                                  "branch": a["data-branch"], "pi": {}, "components": {}, "predicates": {}, "img": None,
                                  "id": a["id"], "details": 0, "terms": {}, "after": {}, "chosen_row": None})
        if not self.sections:
            return
        s = self.sections[-1]
        if tag == "details":
            s["details"] += 1
        if tag == "tr" and "data-term-action" in a:
            i = int(a["data-term-action"])
            s["after"][i] = float(a["data-after"])
            if "data-terms" in a:
                s["terms"][i] = [float(v) for v in a["data-terms"].split()]
            if "chosen" in a["class"].split():
                s["chosen_row"] = i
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
    # a trace without every action's terms: the overview draws the recorded shares of the margin
    assert sec["terms"] == {} and sec["after"] == {0: 1.0, 1: 1.15}
    assert {(k, v) for c, _, k, v, _, _ in page.segs if c == "prior"} == {("sama", 0.2), ("dana", 0.05)}
    # with them (this version's trace): every action's beta_t w_k h_hat_k(s, a), the taken one's in the overview
    terms = [[0.1, -0.1, 0.0, 0.0], [0.3, -0.05, 0.0, 0.0]]          # score = Q + sum, margin shares = a - b
    (tmp_path / TRACE_FILE).write_text(json.dumps(header) + "\n" + json.dumps({**rec, "terms": terms}) + "\n")
    page = Page()
    page.feed(render_html(tmp_path)[0])
    (sec,) = page.sections
    assert sec["terms"] == dict(enumerate(terms)) and sec["after"] == {0: 1.0, 1: 1.15} and sec["chosen_row"] == 1
    assert {(k, v) for c, _, k, v, _, _ in page.segs if c == "prior"} == {("sama", 0.3), ("dana", -0.05)}
    assert not [s for s in page.segs if s[0] == "shaping"]                   # no reward records: no shaping bars


def _episode(folder, k):
    _, episodes = read_trace(folder)
    return ([r for r in episodes[k] if r["kind"] == "decision"],
            {r["step"]: r for r in episodes[k] if r["kind"] == "reward"})


def test_the_trace_holds_every_actions_terms(doorkey):
    """trace.jsonl's ``terms``: beta_t w_k h_hat_k(s, a) of every action; the chosen one's are the
    record's components, and each action's sum minus log Z is its own log-odds change."""
    header, _ = read_trace(doorkey)
    decisions, _ = _episode(doorkey, 0)
    assert any(abs(v) > 1e-3 for r in decisions for row in r["terms"] for v in row)
    for rec in decisions:
        terms = rec["terms"]
        assert len(terms) == 7 and all(len(row) == 4 for row in terms)
        assert dict(zip(header["components"], terms[rec["action"]])) == rec["components"]
        for i, row in enumerate(terms):
            assert math.fsum(row) - rec["log_z"] == pytest.approx(math.log(rec["pi_prior"][i] / rec["pi"][i]), abs=1e-9)


def test_the_overview_plots_the_prior_and_the_shaping_of_every_step(doorkey):
    text, episode, n = render_html(doorkey, 0)
    page = Page()
    page.feed(text)
    header, _ = read_trace(doorkey)
    decisions, rewards = _episode(doorkey, 0)
    assert page.svgs == 1 and text.index("<svg") < text.index('<section class="step"')      # above the decisions
    # one bar segment per step and non-zero term: the prior's terms on the taken action, by sub-score ...
    prior = {(t, k): v for chart, t, k, v, _, _ in page.segs if chart == "prior"}
    assert prior == {(r["t"], k): v for r in decisions for k, v in zip(header["components"], r["terms"][r["action"]])
                     if v != 0}
    # ... and the shaping's increments, by predicate
    shaping = {(t, k): v for chart, t, k, v, _, _ in page.segs if chart == "shaping"}
    assert shaping == {(r["t"], k): v for r in decisions for k, v in rewards[r["step"]]["increments"].items() if v != 0}
    assert len({t for t, _ in prior}) > 10 and len({t for t, _ in shaping}) > 3
    zero = {chart: pts[0][1] for chart, name, pts in page.lines if name == "zero"}
    for chart, sums in (("prior", {r["t"]: math.fsum(r["terms"][r["action"]]) for r in decisions}),
                        ("shaping", {r["t"]: rewards[r["step"]]["shaped"] - rewards[r["step"]]["reward"]
                                     for r in decisions})):
        segs = [s for s in page.segs if s[0] == chart]
        # one scale per chart: a bar's height is |value| times the same pixels per unit
        ratios = [h / abs(v) for *_, v, _, h in segs if h > 3]
        scale = sum(ratios) / len(ratios)
        assert max(ratios) == pytest.approx(min(ratios), rel=0.01)
        # stacked: the positive terms of a step fill zero..(their sum) upwards, the negative ones downwards
        for t in {s[1] for s in segs}:
            up = [s for s in segs if s[1] == t and s[3] > 0]
            down = [s for s in segs if s[1] == t and s[3] < 0]
            if up:
                assert min(s[4] for s in up) == pytest.approx(zero[chart] - scale * sum(s[3] for s in up), abs=0.3)
                assert max(s[4] + s[5] for s in up) == pytest.approx(zero[chart], abs=0.1)
            if down:
                assert max(s[4] + s[5] for s in down) == pytest.approx(zero[chart] - scale * sum(s[3] for s in down),
                                                                       abs=0.3)
        # the sum of each step as a line over the bars
        (line,) = [pts for c, name, pts in page.lines if c == chart and name in ("sum of the terms", "r' - r")]
        assert [y for _, y in line] == pytest.approx([zero[chart] - scale * sums[r["t"]] for r in decisions], abs=0.3)
        assert [x for x, _ in line] == sorted(x for x, _ in line) and len(line) == n
    # a legend with every name, each in its own colour
    assert [name for chart, name, _ in page.swatches if chart == "prior"] == header["components"]
    assert [name for chart, name, _ in page.swatches if chart == "shaping"] == header["predicates"]
    assert len({fill for *_, fill in page.swatches}) == 7


def test_every_decision_has_an_anchor_and_every_actions_terms(doorkey):
    text, _, _ = render_html(doorkey, 0)
    page = Page()
    page.feed(text)
    decisions, _ = _episode(doorkey, 0)
    assert [s["id"] for s in page.sections] == [f"t{r['t']}" for r in decisions]
    # every in-page link lands on an element; each decision is linked from its column in both charts
    # and from the list
    assert page.links and set(page.links) <= page.ids
    assert all(page.links.count(f"t{r['t']}") == 3 for r in decisions)
    assert page.links.count("overview") == len(decisions) and "overview" in page.ids
    for sec, rec in zip(page.sections, decisions):
        assert sec["details"] == 1 and sec["chosen_row"] == rec["action"]
        assert sec["terms"] == dict(enumerate(rec["terms"]))                  # all 7 actions, not only the chosen
        for i, row in sec["terms"].items():
            assert sec["after"][i] == pytest.approx(math.fsum(row) - rec["log_z"], abs=1e-9)


def test_every_traced_episode_gets_a_page_linked_to_the_others(cartpole, tmp_path, capsys):
    out = tmp_path / "view.html"
    assert run.main(["--explain", str(cartpole), "--html", "--html-out", str(out)]) == 0
    capsys.readouterr()
    order = sorted(read_trace(cartpole)[1])
    assert order == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["view-ep0.html", "view-ep1.html", "view-ep2.html", "view.html"]
    assert out.read_text() == (tmp_path / "view-ep0.html").read_text()     # the default: the first, beta_t > 0
    for k in order:
        page = Page()
        page.feed((tmp_path / f"view-ep{k}.html").read_text())
        decisions, _ = _episode(cartpole, k)
        assert [s["step"] for s in page.sections] == [r["step"] for r in decisions]
        rel = {r: (e, href) for r, e, href in page.episode_links if r}
        assert rel == {**({"prev": (k - 1, f"view-ep{k - 1}.html")} if k > 0 else {}),
                       **({"next": (k + 1, f"view-ep{k + 1}.html")} if k < 2 else {})}
        assert {(e, href) for r, e, href in page.episode_links if not r} == {(j, f"view-ep{j}.html")
                                                                           for j in order if j != k}
    # a folder that does not exist is refused before anything is written
    with pytest.raises(SystemExit) as exc:
        run.main(["--explain", str(cartpole), "--html", "--html-out", str(tmp_path / "no" / "view.html")])
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
    assert len(list(tmp_path.iterdir())) == 4


def _decision(t, beta, terms=True):
    pi = [0.5, 0.5]
    rec = {"kind": "decision", "branch": "sample", "step": 2 * t, "state": "a", "action": 1, "beta": beta,
           "p_base": 0.5, "p_prior": 0.5, "log_odds": 0.0, "log_z": 0.0,
           "components": {"sama": 0.0, "dana": 0.0, "bheda": 0.0, "danda": 0.0}, "pi": pi, "pi_prior": pi,
           "t": t, "frame": None}
    return {**rec, "terms": [[0.0] * 4, [0.0] * 4]} if terms else rec


def test_the_default_episode_is_the_first_with_beta_above_zero(tmp_path):
    header = {"kind": "header", "components": ["sama", "dana", "bheda", "danda"], "action_names": ["l", "r"],
              "predicates": [], "task": "T", "algo": "h-ppo", "seed": 0}
    for betas, default in (({0: [0.0, 0.0], 1: [0.0, 0.2], 2: [0.1]}, 1), ({3: [0.0], 5: [0.0]}, 3),
                           ({0: [0.4], 1: [0.2]}, 0)):
        folder = tmp_path / str(default) / str(len(betas))
        folder.mkdir(parents=True)
        recs = [{**_decision(t, b), "episode": k} for k, bs in betas.items() for t, b in enumerate(bs)]
        (folder / TRACE_FILE).write_text("\n".join(json.dumps(r) for r in [header, *recs]) + "\n")
        path, episode, n = write_html(folder)
        assert (episode, n) == (default, len(betas[default]))
        assert path.read_text() == (folder / f"explain-ep{default}.html").read_text()
        assert sorted(p.name for p in folder.glob("explain-ep*.html")) == [f"explain-ep{k}.html" for k in betas]
