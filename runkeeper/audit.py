"""The audit trail (Sec. III-D, Fig. 1, Sec. VIII-A): why each sampled decision was made and why each
shaped reward was paid, recorded during training and explained afterwards.

Training writes ``audit.jsonl`` in the run folder, one JSON object a line:

* a ``header`` with the component names, action names, predicate names, alpha, gamma and lambda;
* ``decision`` records of a *sampled* action (``branch`` "sample": A2C/PPO's draw from pi', "sir":
  the pick among K candidates, "explore": Alg. 1 l.5's softmax draw): step, a state id (the SimHash
  code of the observation), the chosen action, its base probability pi(a|s) and biased probability
  pi'(a|s), each component's contribution beta_t * w_k * h_hat_k(s, a), log Z_s, and ``count``, the
  memory's visit count of the chosen (s, a) slot (0: the memory had never seen it); by Sec. III-D
  ``log pi'(a|s) - log pi(a|s) = sum_k contribution_k - log Z_s`` exactly;
* ``decision`` records of Alg. 1 l.6's greedy argmax (``branch`` "greedy"): no probability moved
  there, so the record explains the *margin* of the chosen action a over the runner-up b,
  ``[Q(a) + beta_t HP(a)] - [Q(b) + beta_t HP(b)] = q_margin + sum_k beta_t w_k (h_hat_k(a) - h_hat_k(b))``
  exactly, and ``q_choice``, the action argmax Q alone would have taken;
* ``reward`` records: the training reward r, the shaped r', and the per-predicate increments
  ``lambda * alpha_j * (gamma * psi_j(s') - psi_j(s))`` whose sum is r' - r.

The log is bounded: one record of each kind every ``every = ceil(total_steps / max_records)``
steps (sub-env 0 only), so it never holds more than ``max_records`` of each.  Recording draws no
random numbers.  ``python run.py --explain RUN_DIR [--step N | --last K]`` prints it readably.

Beside it, ``trace.jsonl`` follows a few whole episodes of sub-env 0 (``TRACE_AT``: the first, and
the first to start after 50% and after 90% of the budget), every decision of each up to
``TRACE_STEPS``: the same records with the whole distributions pi and pi' (DQN's greedy branch: Q and
Q + beta_t HP) and every action's terms beta_t w_k h_hat_k(s, a) (``terms``), the shaped reward of
each step, and a PNG frame of the state where the task renders (rendered from a copy of the env
where the env can be copied, so that the training env is never touched).  ``run.py --explain
RUN_DIR --html`` draws the traced episodes as pages (``runkeeper/explain_view.py``).  It costs a
decomposition and a frame per traced step, at most ``len(TRACE_AT) * TRACE_STEPS`` of them in a run,
and changes nothing in audit.jsonl.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from hp_hr.potential import phi_increments
from hp_hr.prior import COMPONENTS, HeuristicPrior

AUDIT_FILE = "audit.jsonl"
TRACE_FILE = "trace.jsonl"
#: sub-env 0's first episode to start after each of these fractions of the budget is traced
TRACE_AT = (0.0, 0.5, 0.9)
#: at most this many decisions of a traced episode are recorded
TRACE_STEPS = 256


class AuditLog:
    """Bounded, append-only decision and reward log of one run (see module doc); with ``trace`` also
    the trace of a few whole episodes.  ``tally``, when set (``runkeeper.track.Tracker`` under
    ``--track``), receives the record of *every* decision and shaped reward of sub-env 0, not only the
    sampled ones audit.jsonl keeps: the tracker's curves are means over all of them."""

    tally = None

    def __init__(self, run_dir: Path, total_steps: int, prior: HeuristicPrior | None,
                 action_names: Sequence[str] = (), predicate_names: Sequence[str] = (),
                 alpha: Sequence[float] = (), gamma: float = 0.99, lam: float = 0.0,
                 max_records: int = 2000, enabled: bool = True, resume: bool = False,
                 trace: bool = False, meta: dict | None = None):
        self.enabled = enabled
        self.prior = prior
        self.every = max(1, math.ceil(total_steps / max(1, max_records)))
        self.alpha = np.asarray(alpha, dtype=np.float64)
        self.gamma, self.lam = gamma, lam
        self._next_decision = 0
        self._next_reward = 0
        self.fh = None
        path = Path(run_dir) / AUDIT_FILE
        if enabled and resume and path.exists():
            self.fh = open(path, "a")            # continued by ``load_state_dict`` (a resumed run)
        elif enabled:
            self.fh = open(path, "w")
            self._write({"kind": "header", "components": list(COMPONENTS),
                         "weights": prior.w.tolist() if prior is not None else None,
                         "action_names": list(action_names), "predicates": list(predicate_names),
                         "alpha": self.alpha.tolist(), "gamma": gamma, "lam": lam, "every": self.every})
        # the trace: sub-env 0's episodes starting after each TRACE_AT point (the first one at once)
        self.trace_points = [int(f * total_steps) for f in TRACE_AT] if enabled and trace and prior is not None else []
        self._traced = 1 if self.trace_points else 0        # traces started
        self.tracing = bool(self.trace_points)
        self._trace_t = 0                                    # decisions recorded in the current trace
        self._trace_step: int | None = None                  # the step of the last traced decision
        self.tfh = None
        tpath = Path(run_dir) / TRACE_FILE
        if self.trace_points and resume and tpath.exists():
            self.tfh = open(tpath, "a")
        elif self.trace_points:
            self.tfh = open(tpath, "w")
            self._trace({"kind": "header", "components": list(COMPONENTS), "weights": prior.w.tolist(),
                         "action_names": list(action_names), "predicates": list(predicate_names),
                         "alpha": self.alpha.tolist(), "gamma": gamma, "lam": lam, "trace_at": list(TRACE_AT),
                         "trace_steps": TRACE_STEPS, **(meta or {})})

    def _write(self, rec: dict) -> None:
        self.fh.write(json.dumps(rec) + "\n")
        self.fh.flush()

    def _trace(self, rec: dict) -> None:
        self.tfh.write(json.dumps(rec) + "\n")
        self.tfh.flush()

    @property
    def trace_live(self) -> bool:
        """A traced episode is running and has room for more decisions."""
        return self.tracing and self._trace_t < TRACE_STEPS

    def episode_end(self, step: int) -> None:
        """Sub-env 0's episode ended at ``step``: a running trace is complete, and the next episode is
        traced when the budget has passed the next ``TRACE_AT`` point."""
        self.tracing = False
        if self._traced < len(self.trace_points) and step >= self.trace_points[self._traced]:
            self.tracing, self._traced, self._trace_t = True, self._traced + 1, 0

    def _trace_extra(self, step: int, frame) -> dict:
        self._trace_t += 1
        self._trace_step, self._trace_ep = step, self._traced - 1
        return {"episode": self._traced - 1, "t": self._trace_t - 1, "frame": frame() if frame is not None else None}

    def decision_due(self, step: int) -> bool:
        return self.enabled and self.prior is not None and (step >= self._next_decision or self.trace_live
                                                             or self.tally is not None)

    def reward_due(self, step: int) -> bool:
        return self.shaping_on and step >= self._next_reward

    @property
    def shaping_on(self) -> bool:
        return self.enabled and self.lam != 0.0 and self.alpha.size > 0

    def reward_wanted(self, step: int) -> bool:
        """The shaped reward of ``step`` goes somewhere: audit.jsonl, the trace or the tally."""
        return self.reward_due(step) or self.trace_reward_due(step) or (self.shaping_on and self.tally is not None)

    def decision(self, step: int, state_id: int, action: int, logits: torch.Tensor, h_hat: torch.Tensor,
                 beta: float, branch: str = "sample", frame=None, count: int | None = None) -> None:
        """Record one sampled decision of sub-env 0: ``logits [A]`` of pi_theta, ``h_hat [A, 4]``; in
        audit.jsonl when due, in the trace (with ``frame()``, base64 PNG or None) when one runs.
        ``count``: the memory's visit count of the chosen (s, a) slot (0: never visited), or None."""
        d = self.prior.decompose(logits[None], h_hat[None], beta)
        logp = torch.log_softmax(logits.double(), -1)
        a = int(action)
        contrib = d.contrib[0, a].tolist()
        rec = {"kind": "decision", "branch": branch, "step": int(step), "state": format(int(state_id), "x"),
               "action": a, "beta": float(beta), "p_base": float(logp[a].exp()),
               "p_prior": float((logp[a] + d.log_odds[0, a]).exp()),
               "log_odds": float(d.log_odds[0, a]), "log_z": float(d.log_z[0]),
               "components": dict(zip(COMPONENTS, contrib))}
        if count is not None:
            rec["count"] = int(count)
        if self.tally is not None:
            self.tally(rec)
        if step >= self._next_decision:
            self._write(rec)
            self._next_decision = step + self.every
        if self.trace_live:
            self._trace({**rec, "pi": logp.exp().tolist(), "pi_prior": (logp + d.log_odds[0]).exp().tolist(),
                         "terms": d.contrib[0].tolist(), **self._trace_extra(step, frame)})

    def greedy_decision(self, step: int, state_id: int, action: int, q: np.ndarray, h_hat: np.ndarray,
                        beta: float, frame=None, count: int | None = None) -> None:
        """Record one argmax decision of sub-env 0 (Alg. 1 l.6): ``q [A]``, ``h_hat [A, 4]``; the named
        contributions to the margin of the chosen action over the runner-up (see the module doc), and
        ``count`` as in ``decision``."""
        q = np.asarray(q, dtype=np.float64)
        contrib = beta * np.asarray(h_hat, dtype=np.float64) * self.prior.w          # [A, 4]
        score = q + contrib.sum(-1)
        a = int(action)
        if len(q) > 1:
            others = np.delete(np.arange(len(q)), a)
            b = int(others[np.argmax(score[others])])
        else:
            b = a
        rec = {"kind": "decision", "branch": "greedy", "step": int(step), "state": format(int(state_id), "x"),
               "action": a, "beta": float(beta), "runner_up": b, "margin": float(score[a] - score[b]),
               "q_margin": float(q[a] - q[b]), "q_choice": int(np.argmax(q)),
               "components": dict(zip(COMPONENTS, (contrib[a] - contrib[b]).tolist()))}
        if count is not None:
            rec["count"] = int(count)
        if self.tally is not None:
            self.tally(rec)
        if step >= self._next_decision:
            self._write(rec)
            self._next_decision = step + self.every
        if self.trace_live:
            self._trace({**rec, "q": q.tolist(), "score": score.tolist(), "terms": contrib.tolist(),
                         **self._trace_extra(step, frame)})

    def trace_reward_due(self, step: int) -> bool:
        """The reward of the step whose decision the trace just recorded."""
        return self.tfh is not None and self._trace_step == step

    def reward(self, step: int, reward: float, shaped: float, psi_s: np.ndarray | None, psi_next: np.ndarray | None,
               terminated: bool, names: Sequence[str]) -> None:
        """Record one shaped reward of sub-env 0 with its per-predicate increments (in audit.jsonl when
        due, in the trace when its decision was traced)."""
        inc = (phi_increments(psi_s, psi_next, self.alpha, self.gamma, self.lam, terminated)
               if psi_s is not None and self.alpha.size > 0 else np.zeros(0))
        rec = {"kind": "reward", "step": int(step), "reward": float(reward), "shaped": float(shaped),
               "terminated": bool(terminated), "increments": dict(zip(names, inc.tolist()))}
        if self.tally is not None and self.shaping_on:
            self.tally(rec)
        if self.reward_due(step):
            self._write(rec)
            self._next_reward = step + self.every
        if self.trace_reward_due(step):
            self._trace({**rec, "episode": self._trace_ep})
            self._trace_step = None

    def state_dict(self) -> dict:
        """What a checkpoint needs to continue the log: the sampling schedule, the trace's progress and
        the files' lengths."""
        return {"next_decision": self._next_decision, "next_reward": self._next_reward,
                "bytes": self.fh.tell() if self.fh is not None else 0,
                "trace": {"traced": self._traced, "tracing": self.tracing, "t": self._trace_t,
                          "bytes": self.tfh.tell() if self.tfh is not None else 0}}

    @staticmethod
    def _cut(fh, size: int):
        path = Path(fh.name)
        fh.close()
        os.truncate(path, min(size, path.stat().st_size))
        return open(path, "a")

    def load_state_dict(self, state: dict, step: int = 0) -> None:
        """Continue after a checkpoint (of training step ``step``): records written after it are cut
        off, so none is duplicated."""
        self._next_decision, self._next_reward = state["next_decision"], state["next_reward"]
        if self.fh is not None and state["bytes"] > 0:
            self.fh = self._cut(self.fh, state["bytes"])
        trace = state["trace"]
        if self.tfh is not None:
            self._traced, self.tracing, self._trace_t = trace["traced"], trace["tracing"], trace["t"]
            if trace["bytes"] > 0:
                self.tfh = self._cut(self.tfh, trace["bytes"])

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()
        if self.tfh is not None:
            self.tfh.close()


class Audit:
    """What an algorithm's loop calls: sub-env 0's decisions and shaped rewards, recorded when due.

    It knows the inputs every learner has: the state id is the SimHash code of the observation (the
    HP memory's), the predicate names and alpha come from the task's envs, and continuous learners
    name their K candidates ("candidate k of K"; the base policy over them is uniform, since pi_theta
    drew them).  On when the prior or the shaping is on, unless ``--no-audit``.  It reads what the loop
    computed anyway and draws no random numbers.
    """

    def __init__(self, args, run_dir: Path, task, envs, hook, resume: bool = False, candidates: int = 0):
        from hp_hr.potential import PredicateWrapper
        from runkeeper.envs import action_names
        self.hook = hook
        self.envs = envs
        self.names = tuple(task.predicate_names)
        self._frames = True                  # False once sub-env 0 turned out not to render
        first = envs.envs[0]
        alpha = np.asarray(first.alpha if isinstance(first, PredicateWrapper) else (), dtype=np.float64)
        discrete = hasattr(first.action_space, "n")
        actions = ([f"candidate {k} of {candidates}" for k in range(candidates)] if candidates
                   else action_names(first) if discrete else [])
        on = args.audit and (hook is not None or (args.lam != 0 and alpha.size > 0))
        meta = {"task": task.name, "algo": args.algo, "seed": args.seed, "total_steps": args.total_steps}
        self.log = AuditLog(run_dir, args.total_steps, hook.prior if hook is not None else None, actions, self.names,
                            alpha, args.gamma, args.lam, max_records=args.audit_records, enabled=on, resume=resume,
                            trace=True, meta=meta)

    def decision_due(self, step: int) -> bool:
        return self.log.decision_due(step)

    def reward_due(self, step: int) -> bool:
        return self.log.reward_due(step)

    def episode_end(self, step: int) -> None:
        """Sub-env 0's episode ended (``Keeper.track``): the trace's episode boundary."""
        if self.log.trace_points:
            self.log.episode_end(step)

    def _state(self, obs) -> int:
        return int(self.hook.memory.codes(np.asarray(obs)[:1])[0])

    def _frame(self) -> str | None:
        """Sub-env 0's current state as a base64 PNG, or None where the task does not render.  An env
        that can be copied is rendered from a copy, so that the training env gains no renderer (a
        pygame surface would stop it from pickling into a checkpoint); ALE, Box2D and procgen, which are
        never pickled, are rendered in place."""
        import base64
        import copy

        from runkeeper.checkpoint import NOT_RESTORABLE
        from runkeeper.track import enable_rgb_render, png_bytes
        if not self._frames:
            return None
        base = self.envs.envs[0].unwrapped
        try:
            if not type(base).__module__.startswith(NOT_RESTORABLE):
                try:
                    base = copy.deepcopy(base)
                except Exception:  # noqa: BLE001 -- an env that cannot be copied is rendered in place
                    pass
            frame = base.render() if enable_rgb_render(base) else None
        except Exception:  # noqa: BLE001 -- a renderer that fails must not stop training
            frame = None
        if not isinstance(frame, np.ndarray) or frame.ndim not in (2, 3):
            self._frames = False
            return None
        return base64.b64encode(png_bytes(frame)).decode("ascii")

    def decision(self, step: int, obs, action, logits, h_hat, beta: float, branch: str = "sample") -> None:
        """A sampled decision of sub-env 0: ``action [B]``, pi_theta's ``logits [B, A]`` (None: uniform
        over K candidates), ``h_hat [B, A, 4]``; tensors or arrays."""
        if self.log.decision_due(step):
            h = torch.as_tensor(np.asarray(h_hat[0].cpu() if isinstance(h_hat, torch.Tensor) else h_hat[0]))
            base = torch.zeros(h.shape[0]) if logits is None else torch.as_tensor(
                logits[0].cpu() if isinstance(logits, torch.Tensor) else logits[0])
            self.log.decision(step, self._state(obs), int(action[0]), base, h, beta, branch=branch, frame=self._frame,
                              count=self._count(obs, int(action[0])))

    def greedy(self, step: int, obs, action, q: np.ndarray, h_hat: np.ndarray, beta: float) -> None:
        """An argmax decision of sub-env 0 (DQN's Alg. 1 l.6), explained by its margin."""
        if self.log.decision_due(step):
            self.log.greedy_decision(step, self._state(obs), int(action[0]), q[0], h_hat[0], beta, frame=self._frame,
                                     count=self._count(obs, int(action[0])))

    def _count(self, obs, action: int) -> int:
        """The memory's visit count of sub-env 0's chosen (s, a) slot as the prior just read it (0: the
        slot was never visited); ``action`` indexes the discrete actions, or the K candidates that
        the hook scored last (``PriorHook.last_candidates``).  A read of the table: nothing changes."""
        memory, cand = self.hook.memory, self.hook.last_candidates
        if cand is None:
            stats = memory.query(np.asarray(obs)[:1], self.hook.candidates, action_mix=self.hook._cand_mix)
        else:
            stats = memory.query(np.asarray(obs)[:1], np.asarray(cand)[:1])
        return int(stats.count[0, action])

    def reward(self, step: int, reward, shaped, psi_s, info: dict, terminated, truncated) -> None:
        """Sub-env 0's shaped reward with its per-predicate increments; ``psi_s`` are the predicates of
        the states the step started from, ``info`` the step's (the real s' where an episode ended)."""
        if self.log.reward_wanted(step):
            from hp_hr.potential import final_info_field
            done = np.logical_or(terminated, truncated)
            has_psi = psi_s is not None and "psi" in info
            psi_next = final_info_field(info, "psi", done)[0] if has_psi else None
            self.log.reward(step, float(reward[0]), float(shaped[0]), np.asarray(psi_s[0]) if has_psi else None,
                            psi_next, bool(terminated[0]), self.names)

    def state_dict(self) -> dict:
        return self.log.state_dict()

    def load_state_dict(self, state: dict | None, step: int = 0) -> None:
        if state is not None:
            self.log.load_state_dict(state, step)

    def close(self) -> None:
        self.log.close()


# --------------------------------------------------------------------------------------------
# Reading and explaining
# --------------------------------------------------------------------------------------------

def read_audit(run_dir: str | Path) -> tuple[dict, list[dict]]:
    """(header, records) of a run's audit log; a line being written (incomplete) is skipped."""
    header, records, _ = _read_audit(run_dir)
    return header, records


def _read_audit(run_dir: str | Path) -> tuple[dict, list[dict], list[int]]:
    """(header, records, the line number of each record); ``UsageError`` with one line for a file
    that is not an audit log (binary data, a directory, JSON that is not one object per line)."""
    from runkeeper.cli import UsageError
    path = Path(run_dir) / AUDIT_FILE
    if not path.exists():
        raise FileNotFoundError(f"--explain: {path} does not exist (was the run made with --no-audit, "
                                "or by an algorithm without a prior and without shaping?)")
    if not path.is_file():
        raise UsageError(f"--explain: {path} is not a file; give a run folder whose audit.jsonl run.py wrote")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise UsageError(f"--explain: {path} cannot be read ({exc.strerror})") from None
    header, records, lines = {}, [], []
    for n, line in enumerate(raw.split(b"\n"), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line.decode("utf-8"))
        except UnicodeDecodeError:
            raise UsageError(f"--explain: {path} line {n} is not text (binary data?); it is not an audit log "
                             "written by run.py") from None
        except json.JSONDecodeError:
            continue                     # a record cut short by a kill, or still being written
        if not isinstance(rec, dict):
            raise UsageError(f"--explain: {path} line {n} holds a JSON {type(rec).__name__}, not a record "
                             "(an object); it is not an audit log written by run.py")
        if rec.get("kind") == "header":
            header = rec
        else:
            records.append(rec)
            lines.append(n)
    return header, records, lines
def _signed(items: dict, digits: int = 3) -> tuple[str, str]:
    pos = sorted(((k, v) for k, v in items.items() if v > 0), key=lambda kv: -kv[1])
    neg = sorted(((k, v) for k, v in items.items() if v < 0), key=lambda kv: kv[1])
    fmt = lambda kvs: ", ".join(f"{k} {v:+.{digits}f}" for k, v in kvs) or "none"  # noqa: E731
    return fmt(pos), fmt(neg)


BRANCHES = {"sample": "drawn from pi'", "sir": "SIR pick among the candidates", "greedy": "greedy: argmax Q + beta HP",
            "explore": "exploratory: drawn from softmax(Q/tau + beta HP)"}


def explain_record(rec: dict, header: dict) -> str:
    """One readable line for a decision or reward record."""
    if rec["kind"] == "decision":
        names = header.get("action_names") or []

        def name(a: int) -> str:
            return f"{a} ({names[a]})" if a < len(names) else str(a)

        a = rec["action"]
        pro, con = _signed(rec["components"])
        branch = rec.get("branch", "sample")
        head = f"step {rec['step']:>9}  state {rec['state']}: chose action {name(a)} [{BRANCHES.get(branch, branch)}]"
        # what the memory knew of the chosen (s, a): a never-visited slot's terms are the memory's defaults
        n = rec.get("count")
        seen = "" if n is None else f"; memory: (s, a) seen {n} time{'' if n == 1 else 's'}" if n else \
            "; memory: (s, a) never seen"
        if branch == "greedy":
            alone = ("the prior changed the choice: Q alone picks " + name(rec["q_choice"])
                     if rec["q_choice"] != a else "Q alone picks it too")
            return (f"{head}; margin {rec['margin']:+.3f} over runner-up {name(rec['runner_up'])} = Q "
                    f"{rec['q_margin']:+.3f} + prior (beta {rec['beta']:.3f}), for: {pro}; against: {con}; {alone}{seen}")
        ratio = rec["p_prior"] / rec["p_base"] if rec["p_base"] > 0 else float("inf")
        return (f"{head}; prior made it x{ratio:.2f} as likely (p {rec['p_base']:.3f} -> {rec['p_prior']:.3f}, "
                f"beta {rec['beta']:.3f}); for: {pro}; against: {con}; log Z {rec['log_z']:+.3f}{seen}")
    pro, con = _signed(rec["increments"], 4)
    terminal = " (terminal: Phi(s') = 0)" if rec.get("terminated") else ""
    return (f"step {rec['step']:>9}  reward {rec['reward']:+.3f} -> shaped {rec['shaped']:+.4f}{terminal};"
            f" paid by: {pro}; charged by: {con}")


def explain(run_dir: str | Path, step: int | None = None, last: int | None = None) -> list[str]:
    """Lines for ``--explain``: the records at the step closest to ``step``, or the last ``last``
    records (default 10).  A record that lacks what its kind needs is one line of ``UsageError``."""
    from runkeeper.cli import UsageError
    header, records, numbers = _read_audit(run_dir)
    if not records:
        return ["(the audit log holds no records yet)"]
    for rec, n in zip(records, numbers):
        if not isinstance(rec.get("step"), (int, float)) or rec.get("kind") not in ("decision", "reward"):
            raise UsageError(f"--explain: {Path(run_dir) / AUDIT_FILE} line {n} is not a decision or reward record "
                             "with a step; it is not an audit log written by run.py")
    if step is not None:
        nearest = min(records, key=lambda r: abs(r["step"] - step))["step"]
        chosen = [(r, n) for r, n in zip(records, numbers) if r["step"] == nearest]
    else:
        chosen = list(zip(records, numbers))[-(last or 10):]
    out = []
    for rec, n in chosen:
        try:
            out.append(explain_record(rec, header))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise UsageError(f"--explain: {Path(run_dir) / AUDIT_FILE} line {n}: a {rec['kind']} record that "
                             f"cannot be read ({type(exc).__name__}: {exc}); not written by this version of "
                             "run.py?") from None
    return out


def check_record(rec: dict, tol: float = 1e-6) -> bool:
    """True when a decision record adds up: a sampled decision's components minus log Z equal its
    log-odds change (Sec. III-D); a greedy one's Q margin plus components equal its margin."""
    if rec.get("branch") == "greedy":
        return abs(rec["q_margin"] + sum(rec["components"].values()) - rec["margin"]) <= tol
    return abs(sum(rec["components"].values()) - rec["log_z"] - rec["log_odds"]) <= tol
