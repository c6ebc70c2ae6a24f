"""``run.py --explain RUN_DIR --html``: one self-contained HTML page that shows, for the traced
decisions of one episode (runkeeper/audit.py, ``trace.jsonl``), why each action was taken -- Sec.
III-D made visible:

* the frame of the state, where the task renders (a PNG inside the page);
* pi_theta(.|s) and the biased pi'(.|s) as bars, one pair per action (H-SAC and continuous A2C/PPO:
  per candidate; DQN's greedy branch: Q and Q + beta_t HP, scaled to the state's range);
* the named contributions beta_t w_k h_hat_k(s, a) of sama, dana, bheda and danda to the chosen
  action's log-odds change, with log Z_s, so that sum_k contribution_k - log Z_s = log pi'(a|s) - log pi(a|s)
  reads off the page (DQN's greedy branch: their shares of the margin over the runner-up);
* the shaped reward r' = r + sum_j lambda alpha_j (gamma psi_j(s') - psi_j(s)) with each predicate's
  increment (Fig. 1b);
* every action's terms beta_t w_k h_hat_k(s, a), not only the chosen one's, in a ``<details>`` that
  opens on a click (the trace's ``terms``; a trace without them shows each action's log-odds only).

Above the decisions, an overview of the whole episode as an inline SVG: per step t, the prior's
terms on the taken action by sub-score, and the shaping's increments by predicate, as bars stacked
up (positive) and down (negative) from zero with their sum as a line; each step's column links to
its decision, and a list of links below it does the same.

One page per traced episode: ``write_html`` writes ``<stem>-ep<K>.html`` for every traced episode K
beside the page asked for (default ``RUN_DIR/explain.html``), which is a copy of the page of the chosen
episode, so that the prev/next links between episodes are plain relative links that always resolve
and each page stays one self-contained file of one episode's frames.  Without ``--episode`` the
chosen episode is the first traced one whose beta_t is above 0 somewhere (the later ones run when
beta_t has annealed towards 0 and show little of the prior), or the first one when none is.

The page needs no network and no script: inline CSS, inline SVG, the frames as data: URIs.
"""
from __future__ import annotations

import html
import json
import math
from pathlib import Path

from runkeeper.audit import BRANCHES, TRACE_FILE

CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1100px}
h1{font-size:1.3em} .note{color:#555;font-size:.9em}
section.step{border:1px solid #ccc;border-radius:6px;padding:.6em;margin:.8em 0;display:flex;gap:1em;flex-wrap:wrap}
section.step img{image-rendering:pixelated;max-width:240px;max-height:240px;border:1px solid #999}
.col{min-width:260px;flex:1} table{border-collapse:collapse;font-size:.85em;width:100%}
td{padding:1px 4px;white-space:nowrap} td.bar{width:60%}
.b{display:inline-block;height:.8em;vertical-align:middle}
.pi{background:#8aa8d8} .pp{background:#e08a3c} .pos{background:#4a9b4a} .neg{background:#c84a4a}
tr.chosen td{font-weight:bold} .half{display:inline-block;width:50%;text-align:right}
.half+.half{text-align:left}
nav{margin:.5em 0} nav a,nav b{margin-right:.5em} nav.decisions{font-size:.8em;line-height:1.6}
section.overview svg{max-width:100%;height:auto;border:1px solid #ddd}
details.terms{flex-basis:100%} details.terms summary{cursor:pointer;color:#245}
td.p{color:#2a7a2a} td.n{color:#b03030} a.up{font-size:.8em;font-weight:normal}
"""
#: the colour of each sub-score (Sec. III-A) in the overview, and the colours of the predicates
SUB_COLOURS = {"sama": "#1f77b4", "dana": "#ff7f0e", "bheda": "#2ca02c", "danda": "#d62728"}
PRED_COLOURS = ("#7b4fb0", "#17becf", "#8c564b", "#e377c2", "#bcbd22", "#7f7f7f", "#393b79", "#ad494a")


class TraceError(ValueError):
    """No usable trace: ``run.py`` prints it as one line and exits 2."""


def read_trace(run_dir: str | Path) -> tuple[dict, dict[int, list[dict]]]:
    """(header, {episode: records in order}) of a run's trace; a line being written is skipped."""
    path = Path(run_dir) / TRACE_FILE
    if not path.exists():
        raise TraceError(f"--explain --html: {path} does not exist (the trace is written by H-variants with the "
                         "audit on, by this version of the code; a run without the prior has no decisions to show)")
    header, episodes = {}, {}
    with open(path) as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("kind") == "header":
                header = rec
            else:
                episodes.setdefault(int(rec["episode"]), []).append(rec)
    return header, episodes


def _bar(value: float, cls: str, scale: float = 1.0) -> str:
    width = max(0.0, min(100.0, 100.0 * value / scale)) if scale > 0 else 0.0
    return f'<span class="b {cls}" style="width:{width:.1f}%"></span>'


def _signed_bar(value: float, scale: float) -> str:
    """A bar growing right (green) for a positive value, left (red) for a negative one."""
    width = min(100.0, 100.0 * abs(value) / scale) if scale > 0 else 0.0
    bar = f'<span class="b {"pos" if value >= 0 else "neg"}" style="width:{width:.1f}%"></span>'
    return (f'<span class="half">{bar if value < 0 else ""}</span>'
            f'<span class="half">{bar if value >= 0 else ""}</span>')


def _action_name(header: dict, a: int) -> str:
    names = header.get("action_names") or []
    return f"{a} ({names[a]})" if a < len(names) and names[a] != str(a) else str(a)


def _distribution_rows(rec: dict, header: dict) -> str:
    a = rec["action"]
    rows = []
    if rec.get("branch") == "greedy":
        q, score = rec["q"], rec["score"]
        lo, hi = min(q + score), max(q + score)
        span = hi - lo or 1.0
        rows.append('<tr><th>action</th><th>Q</th><th>Q + beta HP</th><th class="bar">(scaled to this state)</th></tr>')
        for i, (qi, si) in enumerate(zip(q, score)):
            rows.append(f'<tr class="{"chosen" if i == a else ""}" data-action="{i}" data-q="{qi!r}" data-score="{si!r}">'
                        f'<td>{html.escape(_action_name(header, i))}</td><td>{qi:+.3f}</td><td>{si:+.3f}</td>'
                        f'<td class="bar">{_bar(qi - lo, "pi", span)}<br>{_bar(si - lo, "pp", span)}</td></tr>')
    else:
        rows.append('<tr><th>action</th><th>pi</th><th>pi\'</th><th class="bar">'
                    '<span class="b pi" style="width:1em"></span> pi &nbsp;<span class="b pp" style="width:1em"></span> '
                    'pi\'</th></tr>')
        for i, (p, pp) in enumerate(zip(rec["pi"], rec["pi_prior"])):
            rows.append(f'<tr class="{"chosen" if i == a else ""}" data-action="{i}" data-pi="{p!r}" data-pi-prior="{pp!r}">'
                        f'<td>{html.escape(_action_name(header, i))}</td><td>{p:.3f}</td><td>{pp:.3f}</td>'
                        f'<td class="bar">{_bar(p, "pi")}<br>{_bar(pp, "pp")}</td></tr>')
    return "<table class=\"dist\">" + "".join(rows) + "</table>"


def _contribution_rows(items: dict, kind: str, scale: float) -> str:
    return "".join(f'<tr data-{kind}="{html.escape(k)}" data-value="{v!r}"><td>{html.escape(k)}</td><td>{v:+.4f}</td>'
                   f'<td class="bar">{_signed_bar(v, scale)}</td></tr>' for k, v in items.items())


def _step_section(rec: dict, reward: dict | None, header: dict, scale: float, reward_scale: float) -> str:
    a, branch = rec["action"], rec.get("branch", "sample")
    head = (f'<h3>t = {rec["t"]} (training step {rec["step"]}): action {html.escape(_action_name(header, a))}'
            f' <span class="note">[{html.escape(BRANCHES.get(branch, branch))}; beta_t {rec["beta"]:.3f}]</span>'
            ' <a class="up" href="#overview">overview</a></h3>')
    frame = (f'<img alt="frame at step {rec["step"]}" src="data:image/png;base64,{rec["frame"]}">'
             if rec.get("frame") else '<p class="note">(no frame: the task does not render)</p>')
    if branch == "greedy":
        why = (f'<p>margin over the runner-up {html.escape(_action_name(header, rec["runner_up"]))}: '
               f'{rec["margin"]:+.4f} = Q margin {rec["q_margin"]:+.4f} + the prior\'s terms below'
               + ("" if rec["q_choice"] == a else
                  f'; <b>the prior changed the choice</b> (Q alone: {html.escape(_action_name(header, rec["q_choice"]))})')
               + '</p>')
    else:
        ratio = rec["p_prior"] / rec["p_base"] if rec["p_base"] > 0 else float("inf")
        why = (f'<p>pi\'(a|s) / pi(a|s) = {rec["p_prior"]:.4f} / {rec["p_base"]:.4f} = x{ratio:.3f}: '
               f'sum of the terms below {sum(rec["components"].values()):+.4f} minus log Z {rec["log_z"]:+.4f} '
               f'= log-odds {rec["log_odds"]:+.4f}</p>')
    comps = ('<table class="components"><tr><th colspan="3">prior (Sec. III-D): '
             + ("beta_t w_k (h_hat_k(a) - h_hat_k(b))" if branch == "greedy" else "beta_t w_k h_hat_k(s, a)")
             + '</th></tr>' + _contribution_rows(rec["components"], "component", scale) + "</table>")
    if reward is not None:
        shaped = (f'<p>reward r {reward["reward"]:+.3f} &rarr; shaped r\' {reward["shaped"]:+.4f}'
                  + (" (terminal: Phi(s') = 0)" if reward.get("terminated") else "") + "</p>")
        if reward["increments"]:
            shaped += ('<table class="increments"><tr><th colspan="3">shaping (Fig. 1b): '
                       "lambda alpha_j (gamma psi_j(s') - psi_j(s))</th></tr>"
                       + _contribution_rows(reward["increments"], "predicate", reward_scale) + "</table>")
    else:
        shaped = '<p class="note">(no reward record for this step)</p>'
    return (f'<section class="step" id="t{rec["t"]}" data-t="{rec["t"]}" data-step="{rec["step"]}" data-action="{a}" '
            f'data-branch="{html.escape(branch)}">'
            f'<div>{frame}</div><div class="col">{head}{why}{_distribution_rows(rec, header)}</div>'
            f'<div class="col">{comps}{shaped}</div>{_all_terms(rec, header)}</section>')


def _all_terms(rec: dict, header: dict) -> str:
    """Every action's terms beta_t w_k h_hat_k(s, a) in a ``<details>`` (the trace's ``terms``), with
    their sum and what it does to that action (log pi'/pi, or Q + beta_t HP on the greedy branch)."""
    a, greedy = rec["action"], rec.get("branch") == "greedy"
    names = list(header.get("components") or rec["components"])
    terms = rec.get("terms")
    last = "Q + sum = Q + beta_t HP" if greedy else "sum - log Z = log pi'/pi"
    rows = ['<tr><th>action</th>' + "".join(f"<th>{html.escape(k)}</th>" for k in names)
            + f'<th>sum</th><th>{html.escape(last)}</th></tr>']
    n = len(rec["q"] if greedy else rec["pi"])
    for i in range(n):
        if greedy:
            after = rec["score"][i]
        else:
            after = (math.log(rec["pi_prior"][i] / rec["pi"][i]) if rec["pi"][i] > 0 and rec["pi_prior"][i] > 0
                     else float("nan"))
        cells = "".join(f'<td class="{"p" if v > 0 else "n" if v < 0 else ""}">{v:+.4f}</td>' for v in terms[i]) \
            if terms is not None else f'<td colspan="{len(names)}" class="note">(not in this trace)</td>'
        total = f"{sum(terms[i]):+.4f}" if terms is not None else ""
        data = f' data-terms="{" ".join(repr(float(v)) for v in terms[i])}"' if terms is not None else ""
        rows.append(f'<tr class="act{" chosen" if i == a else ""}" data-term-action="{i}"{data} data-after="{after!r}">'
                    f'<td>{html.escape(_action_name(header, i))}</td>{cells}<td>{total}</td><td>{after:+.4f}</td></tr>')
    note = ("" if terms is not None else
            '<p class="note">This trace records the split of the chosen action only (written before the trace '
            'held every action\'s terms); the last column still follows from pi and pi\'.</p>')
    return (f'<details class="terms" data-t="{rec["t"]}"><summary>every action\'s terms beta_t w_k h_hat_k(s, a) '
            f'({n} actions)</summary>{note}<table class="all-terms">{"".join(rows)}</table></details>')


def _nice_step(span: float, ticks: int = 4) -> float:
    """A round tick spacing (1, 2 or 5 times a power of ten) giving about ``ticks`` intervals."""
    raw = span / ticks
    mag = 10.0 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)


def _num(v: float) -> str:
    return f"{v:.1f}"


def _chart(kind: str, title: str, names: list[str], colours: list[str], ts: list[int], values: list[list[float]],
           lines: list[tuple[str, str, list[float]]], y0: float, tips: list[str], empty: str = "") -> str:
    """One chart of the overview as an SVG group at height ``y0``: per step t (x), the values of each
    series stacked up from zero (positive) and down (negative), each line of ``lines`` (name, dash,
    values) over them, axes with ticks, and a legend.  Each step's column links to ``#t<t>``."""
    left, width, height, legend_x = 70, 760, 170, 850
    top, n = y0 + 24, len(ts)
    ups = [sum(v for v in row if v > 0) for row in values]
    downs = [sum(v for v in row if v < 0) for row in values]
    hi = max([0.0, *ups, *(v for _, _, ys in lines for v in ys)])
    lo = min([0.0, *downs, *(v for _, _, ys in lines for v in ys)])
    if hi - lo <= 0:
        hi, lo = 1.0, -1.0
    pad = 0.05 * (hi - lo)
    hi, lo = hi + (pad if hi > 0 else 0), lo - (pad if lo < 0 else 0)

    def y(v: float) -> float:
        return top + height * (hi - v) / (hi - lo)

    bw = width / max(n, 1)

    def x(i: float) -> float:
        return left + bw * (i + 0.5)

    out = [f'<g class="chart" data-chart="{kind}"><text x="{left}" y="{y0 + 14}" font-size="13" '
           f'font-weight="bold">{html.escape(title)}</text>']
    # axes: y ticks with a grid, the zero line, x ticks at round steps
    step = _nice_step(hi - lo)
    tick = math.ceil(lo / step) * step
    while tick <= hi + 1e-12:
        yy = _num(y(tick))
        out.append(f'<line x1="{left}" x2="{left + width}" y1="{yy}" y2="{yy}" stroke="#eee"/>'
                   f'<text x="{left - 4}" y="{yy}" font-size="10" text-anchor="end" dominant-baseline="middle">'
                   f'{tick:.3g}</text>')
        tick += step
    out.append(f'<line class="axis" x1="{left}" x2="{left}" y1="{top}" y2="{top + height}" stroke="#333"/>'
               f'<line class="axis" x1="{left}" x2="{left + width}" y1="{top + height}" y2="{top + height}" stroke="#333"/>'
               f'<line class="zero" x1="{left}" x2="{left + width}" y1="{_num(y(0))}" y2="{_num(y(0))}" stroke="#999"/>')
    xstep = max(1, int(_nice_step(max(n - 1, 1), 8)))
    for i in range(0, n, xstep):
        xx = _num(x(i))
        out.append(f'<line x1="{xx}" x2="{xx}" y1="{top + height}" y2="{top + height + 4}" stroke="#333"/>'
                   f'<text x="{xx}" y="{top + height + 15}" font-size="10" text-anchor="middle">{ts[i]}</text>')
    out.append(f'<text x="{left + width / 2}" y="{top + height + 29}" font-size="11" text-anchor="middle">'
               f't (decision of the episode)</text>')
    if empty:
        out.append(f'<text x="{left + width / 2}" y="{top + height / 2}" font-size="12" text-anchor="middle" '
                   f'fill="#777">{html.escape(empty)}</text>')
    # the bars of each step, as one link to its decision
    for i, (t, row) in enumerate(zip(ts, values)):
        up = down = 0.0
        bars = [f'<rect class="col" x="{_num(x(i) - bw / 2)}" y="{top}" width="{_num(bw)}" height="{height}" '
                'fill="transparent"/>']
        for name, colour, v in zip(names, colours, row):
            if v == 0:
                continue
            base = up if v > 0 else down
            y1, y2 = y(base + v), y(base)
            if v > 0:
                up += v
            else:
                down += v
            bars.append(f'<rect class="seg" data-t="{t}" data-name="{html.escape(name)}" data-value="{v!r}" '
                        f'x="{_num(x(i) - bw * 0.4)}" y="{_num(min(y1, y2))}" width="{_num(bw * 0.8)}" '
                        f'height="{abs(y2 - y1):.2f}" fill="{colour}"/>')
        out.append(f'<a href="#t{t}" data-t="{t}"><title>{html.escape(tips[i])}</title>{"".join(bars)}</a>')
    for name, dash, ys in lines:
        pts = " ".join(f"{_num(x(i))},{_num(y(v))}" for i, v in enumerate(ys))
        out.append(f'<polyline class="line" data-name="{html.escape(name)}" data-n="{len(ys)}" points="{pts}" '
                   f'fill="none" stroke="#111" stroke-width="1.2"{f" stroke-dasharray={chr(34)}{dash}{chr(34)}" if dash else ""}/>')
    # the legend
    ly = top + 4
    for name, colour in zip(names, colours):
        out.append(f'<rect class="swatch" data-name="{html.escape(name)}" x="{legend_x}" y="{ly}" width="12" height="12" '
                   f'fill="{colour}"/><text x="{legend_x + 18}" y="{ly + 10}" font-size="11">{html.escape(name)}</text>')
        ly += 18
    for name, dash, _ in lines:
        out.append(f'<line x1="{legend_x}" x2="{legend_x + 12}" y1="{ly + 6}" y2="{ly + 6}" stroke="#111" '
                   f'stroke-width="1.2"{f" stroke-dasharray={chr(34)}{dash}{chr(34)}" if dash else ""}/>'
                   f'<text x="{legend_x + 18}" y="{ly + 10}" font-size="11">{html.escape(name)}</text>')
        ly += 18
    out.append("</g>")
    return "".join(out)


def taken_terms(rec: dict, names: list[str]) -> list[float]:
    """The prior's terms beta_t w_k h_hat_k(s, a) on the taken action a, in the order of ``names``
    (a greedy record without ``terms``: its recorded shares of the margin over the runner-up)."""
    if rec.get("terms") is not None:
        return [float(v) for v in rec["terms"][rec["action"]]]
    return [float(rec["components"].get(k, 0.0)) for k in names]


def _overview(header: dict, decisions: list[dict], rewards: dict) -> str:
    """The episode at a glance (module doc): two charts in one inline SVG, and a link to each decision."""
    names = list(header.get("components") or decisions[0]["components"])
    ts = [r["t"] for r in decisions]
    prior = [taken_terms(r, names) for r in decisions]
    lines = [("sum of the terms", "", [sum(row) for row in prior])]
    if all("log_odds" in r for r in decisions):
        lines.append(("log pi'(a|s) - log pi(a|s)", "4 3", [r["log_odds"] for r in decisions]))
    preds = list(header.get("predicates") or [])
    for rew in rewards.values():
        preds += [k for k in rew["increments"] if k not in preds]
    shaping = [[float(rewards[r["step"]]["increments"].get(k, 0.0)) if r["step"] in rewards else 0.0 for k in preds]
               for r in decisions]
    net = [rewards[r["step"]]["shaped"] - rewards[r["step"]]["reward"] if r["step"] in rewards else 0.0
           for r in decisions]
    tips = [f't = {r["t"]}, training step {r["step"]}, action {_action_name(header, r["action"])}, beta_t {r["beta"]:.3f}'
            for r in decisions]
    prior_tips = [tip + "; " + ", ".join(f"{k} {v:+.4f}" for k, v in zip(names, row)) for tip, row in zip(tips, prior)]
    shaping_tips = [tip + "; " + (", ".join(f"{k} {v:+.4f}" for k, v in zip(preds, row)) or "no shaping")
                    for tip, row in zip(tips, shaping)]
    no_shaping = not preds or not any(v for row in shaping for v in row)
    charts = (_chart("prior", "the prior on the taken action: beta_t w_k h_hat_k(s, a) by sub-score (log-probability)",
                     names, [SUB_COLOURS.get(k, PRED_COLOURS[i % len(PRED_COLOURS)]) for i, k in enumerate(names)],
                     ts, prior, lines, 0, prior_tips)
              + _chart("shaping", "the shaping: lambda alpha_j (gamma psi_j(s') - psi_j(s)) by predicate (reward)",
                       preds, [PRED_COLOURS[i % len(PRED_COLOURS)] for i in range(len(preds))], ts, shaping,
                       [("r' - r", "", net)], 240, shaping_tips,
                       empty="no shaping in this run (lambda = 0 or no predicates)" if no_shaping else ""))
    svg = (f'<svg class="overview" width="1000" height="480" viewBox="0 0 1000 480" '
           f'role="img" font-family="system-ui,sans-serif"><title>overview of the episode</title>{charts}</svg>')
    links = "".join(f'<a href="#t{r["t"]}" data-t="{r["t"]}">{r["t"]}:{html.escape(_action_name(header, r["action"]))}</a>'
                    for r in decisions)
    greedy_note = ('<p class="note">Greedy decisions of a trace without every action\'s terms show their shares of the '
                   'margin over the runner-up.</p>' if any(r.get("branch") == "greedy" and r.get("terms") is None
                                                           for r in decisions) else "")
    return (f'<section class="overview" id="overview"><h2>Overview</h2>{svg}{greedy_note}'
            f'<p class="note">Bars stack each step\'s terms up from zero when positive and down when negative, so '
            f'terms that cancel show as a tall column around a small sum (the line). A column links to its '
            f'decision; so do these:</p><nav class="decisions">{links}</nav></section>')


def _load(run_dir: str | Path) -> tuple[dict, dict[int, list[dict]]]:
    """(header, {episode: records}) of the traced episodes that hold a decision."""
    header, episodes = read_trace(run_dir)
    usable = {k: v for k, v in episodes.items() if any(r["kind"] == "decision" for r in v)}
    if not usable:
        raise TraceError(f"--explain --html: {Path(run_dir) / TRACE_FILE} holds no traced decision yet")
    return header, usable


def default_episode(episodes: dict[int, list[dict]]) -> int:
    """The first traced episode with beta_t > 0 at one of its decisions; the first one when none has."""
    for k in sorted(episodes):
        if any(r["kind"] == "decision" and r["beta"] > 0 for r in episodes[k]):
            return k
    return min(episodes)


def episode_file(stem: str, episode: int, suffix: str = ".html") -> str:
    """The name of the page of traced episode ``episode`` beside the page ``<stem><suffix>``."""
    return f"{stem}-ep{episode}{suffix}"


def _page(run_dir, header: dict, usable: dict[int, list[dict]], episode: int, stem: str, suffix: str) -> tuple[str, int]:
    recs = usable[episode]
    decisions = [r for r in recs if r["kind"] == "decision"]
    rewards = {r["step"]: r for r in recs if r["kind"] == "reward"}
    scale = max((abs(v) for r in decisions for v in r["components"].values()), default=0.0) or 1.0
    reward_scale = max((abs(v) for r in rewards.values() for v in r["increments"].values()), default=0.0) or 1.0
    ret = sum(r["reward"] for r in rewards.values())
    title = (f'{header.get("algo", "?")} on {header.get("task", "?")}, seed {header.get("seed", "?")}: '
             f'traced episode {episode}')
    ended = any(r.get("terminated") for r in rewards.values())
    order = sorted(usable)
    pos = order.index(episode)
    betas = {k: max(r["beta"] for r in v if r["kind"] == "decision") for k, v in usable.items()}
    items = [f'<b data-episode="{k}">episode {k}</b>' if k == episode else
             f'<a class="episode" data-episode="{k}" href="{html.escape(episode_file(stem, k, suffix))}">episode {k}</a>'
             for k in order]
    prev = (f'<a rel="prev" data-episode="{order[pos - 1]}" href="{html.escape(episode_file(stem, order[pos - 1], suffix))}">'
            f'&larr; previous</a>' if pos > 0 else "")
    nxt = (f'<a rel="next" data-episode="{order[pos + 1]}" href="{html.escape(episode_file(stem, order[pos + 1], suffix))}">'
           f'next &rarr;</a>' if pos + 1 < len(order) else "")
    nav = (f'<nav class="episodes">traced episodes (max beta_t: '
           f'{", ".join(f"{k}: {betas[k]:.3f}" for k in order)}): {prev}{"".join(items)}{nxt}</nav>')
    intro = (f'<p>{len(decisions)} decisions from training step {decisions[0]["step"]} to {decisions[-1]["step"]} '
             f'(sub-env 0; the trace follows the first episode to start after {", ".join(f"{100 * f:.0f}%" for f in header.get("trace_at", []))} '
             f'of the {header.get("total_steps", "?")}-step budget, at most {header.get("trace_steps", "?")} decisions each); '
             f'training reward over these steps {ret:+.3f}{" (ended by termination)" if ended else ""}.</p>'
             '<p class="note">Bars: pi_theta (blue) and the biased pi\' (orange) of each action; the prior\'s named terms '
             "(log-probability units) and the shaping's per-predicate increments (reward units) grow right when positive, "
             "left when negative, each on one scale for the whole page (the largest: "
             f"{scale:.4f} and {reward_scale:.4f}). The chosen action is in bold.</p>")
    body = "".join(_step_section(r, rewards.get(r["step"]), header, scale, reward_scale) for r in decisions)
    page = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f'<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>{nav}{intro}'
            f'{_overview(header, decisions, rewards)}{body}</body></html>\n')
    return page, len(decisions)


def render_html(run_dir: str | Path, episode: int | None = None, stem: str = "explain",
                suffix: str = ".html") -> tuple[str, int, int]:
    """The page for traced episode ``episode`` (default: ``default_episode``), its links to the other
    episodes pointing at ``episode_file(stem, K, suffix)``; returns (html, episode, steps)."""
    header, usable = _load(run_dir)
    if episode is None:
        episode = default_episode(usable)
    if episode not in usable:
        raise TraceError(f"--episode: no traced episode {episode}; this run traced {', '.join(map(str, sorted(usable)))}")
    page, n = _page(run_dir, header, usable, episode, stem, suffix)
    return page, episode, n


def write_html(run_dir: str | Path, out: str | Path | None = None, episode: int | None = None) -> tuple[Path, int, int]:
    """Write the page of ``episode`` (default ``default_episode``) at ``out`` (default
    ``RUN_DIR/explain.html``) and, beside it, the page of every traced episode K as
    ``episode_file(stem, K)`` (module doc); nothing is written until every page is made.  Returns
    (path, episode, decisions shown)."""
    path = Path(out) if out else Path(run_dir) / "explain.html"
    stem, suffix = path.stem, path.suffix or ".html"
    header, usable = _load(run_dir)
    if episode is None:
        episode = default_episode(usable)
    if episode not in usable:
        raise TraceError(f"--episode: no traced episode {episode}; this run traced {', '.join(map(str, sorted(usable)))}")
    if not path.parent.is_dir():
        raise TraceError(f"--html-out: the folder {path.parent} does not exist; give a file in an existing folder")
    pages = {k: _page(run_dir, header, usable, k, stem, suffix) for k in sorted(usable)}
    for k, (page, _) in pages.items():
        (path.parent / episode_file(stem, k, suffix)).write_text(page, encoding="utf-8")
    path.write_text(pages[episode][0], encoding="utf-8")
    return path, episode, pages[episode][1]
