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
  increment (Fig. 1b).

The page needs no network and no script: inline CSS, the frames as data: URIs.
"""
from __future__ import annotations

import html
import json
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
"""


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
            f' <span class="note">[{html.escape(BRANCHES.get(branch, branch))}; beta_t {rec["beta"]:.3f}]</span></h3>')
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
    return (f'<section class="step" data-step="{rec["step"]}" data-action="{a}" data-branch="{html.escape(branch)}">'
            f'<div>{frame}</div><div class="col">{head}{why}{_distribution_rows(rec, header)}</div>'
            f'<div class="col">{comps}{shaped}</div></section>')


def render_html(run_dir: str | Path, episode: int | None = None) -> tuple[str, int, int]:
    """The page for traced episode ``episode`` (default: the last one); returns (html, episode, steps)."""
    header, episodes = read_trace(run_dir)
    usable = {k: v for k, v in episodes.items() if any(r["kind"] == "decision" for r in v)}
    if not usable:
        raise TraceError(f"--explain --html: {Path(run_dir) / TRACE_FILE} holds no traced decision yet")
    if episode is None:
        episode = max(usable)
    if episode not in usable:
        raise TraceError(f"--episode: no traced episode {episode}; this run traced {', '.join(map(str, sorted(usable)))}")
    recs = usable[episode]
    decisions = [r for r in recs if r["kind"] == "decision"]
    rewards = {r["step"]: r for r in recs if r["kind"] == "reward"}
    scale = max((abs(v) for r in decisions for v in r["components"].values()), default=0.0) or 1.0
    reward_scale = max((abs(v) for r in rewards.values() for v in r["increments"].values()), default=0.0) or 1.0
    ret = sum(r["reward"] for r in rewards.values())
    title = (f'{header.get("algo", "?")} on {header.get("task", "?")}, seed {header.get("seed", "?")}: '
             f'traced episode {episode}')
    ended = any(r.get("terminated") for r in rewards.values())
    intro = (f'<p>{len(decisions)} decisions from training step {decisions[0]["step"]} to {decisions[-1]["step"]} '
             f'(sub-env 0; the trace follows the first episode to start after {", ".join(f"{100 * f:.0f}%" for f in header.get("trace_at", []))} '
             f'of the {header.get("total_steps", "?")}-step budget, at most {header.get("trace_steps", "?")} decisions each); '
             f'training reward over these steps {ret:+.3f}{" (ended by termination)" if ended else ""}. '
             f'Other traced episodes: {", ".join(str(k) for k in sorted(usable) if k != episode) or "none"} '
             '(<code>--episode K</code>).</p>'
             '<p class="note">Bars: pi_theta (blue) and the biased pi\' (orange) of each action; the prior\'s named terms '
             "(log-probability units) and the shaping's per-predicate increments (reward units) grow right when positive, "
             "left when negative, each on one scale for the whole page (the largest: "
             f"{scale:.4f} and {reward_scale:.4f}). The chosen action is in bold.</p>")
    body = "".join(_step_section(r, rewards.get(r["step"]), header, scale, reward_scale) for r in decisions)
    page = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f'<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>{intro}{body}</body></html>\n')
    return page, episode, len(decisions)


def write_html(run_dir: str | Path, out: str | Path | None = None, episode: int | None = None) -> tuple[Path, int, int]:
    """Write the page (default ``RUN_DIR/explain.html``); returns (path, episode, decisions shown)."""
    page, episode, n = render_html(run_dir, episode)
    path = Path(out) if out else Path(run_dir) / "explain.html"
    path.write_text(page, encoding="utf-8")
    return path, episode, n
