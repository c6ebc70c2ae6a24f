"""Run folders, evaluation, early stopping and the progress bar: what every algorithm shares and what
is not learning logic (docs/design.md §1).  The folder layout is a contract the analysis relies on:

    <out>/<task>/<algo>[+<tag>]/seed<k>/
        config.json    every argument, package versions, git commit, machine
        evals.csv      step,return_mean,return_std,episodes,beta,wall_s,eval_steps,eval_s  (one row per evaluation)
        train.csv      step,episode_return,episode_length,sps,<algorithm metrics>
        summary.json   written atomically at the end: its presence means the run finished
        videos/        with --capture-video: the first episode of each evaluation, as mp4
        events.out.tfevents.*   with --track tensorboard (runkeeper/track.py)

The training episodes' returns and lengths come from gymnasium's ``RecordEpisodeStatistics``, which
``Task.make_env`` puts under the reward clip: on Atari they are native scores.

Evaluation (Sec. V-C): deterministic actions, native rewards, no prior, on envs of their own with
their own seeds (``seed + 10_000 + k`` for episode k, the same episodes at every evaluation).
Early stopping (Sec. V-C): stop when the smoothed evaluation return has not improved for
``patience_frac`` (10%) of the budget -- checked only once ``early_stop_after`` (half) of the budget
has been spent, so that a flat start (a random policy scores the same at every early evaluation)
does not end a run before it has learned anything.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from runkeeper.cli import planned_steps, prior_label
from runkeeper.files import atomic_write, write_json_atomic

#: eval_steps: the env steps the evaluation simulated (every sub-env steps until the longest episode
#: ends); eval_s: its seconds (a time column, like wall_s)
EVAL_FIELDS = ("step", "return_mean", "return_std", "episodes", "beta", "wall_s", "eval_steps", "eval_s")
TRAIN_FIELDS = ("step", "episode_return", "episode_length", "sps")
EVAL_SEED_OFFSET = 10_000


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("torch", "gymnasium", "numpy", "ale-py", "minigrid", "scipy", "box2d", "procgen-mirror"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def git_commit() -> str:
    try:
        here = Path(__file__).resolve().parent
        res = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=5)
        return res.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "") if res.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_dir(out: str | Path, task: str, algo: str, seed: int, tag: str = "") -> Path:
    safe_task = task.replace("/", "_")
    return Path(out) / safe_task / (algo + (f"+{tag}" if tag else "")) / f"seed{seed}"


class CsvLog:
    """Append-only CSV with a fixed header; each row is written with one call and flushed."""

    def __init__(self, path: Path, fields: Sequence[str]):
        self.fields = tuple(fields)
        self.path = Path(path)
        new = not path.exists() or path.stat().st_size == 0
        self.fh = open(path, "a", newline="")
        if new:
            self._write(self.fields)

    def _write(self, values) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        self.fh.write(buf.getvalue())
        self.fh.flush()

    def row(self, **values) -> None:
        self._write([_fmt(values.get(f, "")) for f in self.fields])

    def truncate_after(self, step: float) -> None:
        """Drop rows whose step exceeds ``step`` (rows written after the last checkpoint)."""
        self.fh.close()
        with open(self.path, newline="") as fh:
            rows = list(csv.reader(fh))
        # a row cut short by a kill has the wrong number of fields: drop it with the rest
        keep = [rows[0]] + [r for r in rows[1:] if len(r) == len(rows[0]) and int(r[0]) <= step]
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(keep)
        atomic_write(self.path, lambda fh: fh.write(buf.getvalue().encode()))
        self.fh = open(self.path, "a", newline="")

    def close(self) -> None:
        self.fh.close()


def _fmt(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else str(float(v))
    return str(v)


class EarlyStopper:
    """No improvement of the smoothed evaluation return for ``patience`` steps -> stop (Sec. V-C)."""

    def __init__(self, patience: int, smooth: int = 3):
        self.patience = patience
        self.smooth = smooth
        self.history: list[float] = []
        self.best = -math.inf
        self.best_step = 0

    def update(self, step: int, value: float) -> bool:
        self.history.append(value)
        smoothed = float(np.mean(self.history[-self.smooth:]))
        if smoothed > self.best:
            self.best, self.best_step = smoothed, step
        return step - self.best_step >= self.patience


RUN_FILES = ("evals.csv", "train.csv", "summary.json", "audit.jsonl", "trace.jsonl", "explain.html", "checkpoint.pt",
             "model.pt")
#: what --track, --capture-video, --explain --html and --watch leave, removed with RUN_FILES when a run starts over
RUN_GLOBS = ("events.out.tfevents.*", "videos/eval-step*.mp4", "explain-ep*.html", "videos-watch/watch-episode-*.mp4",
             "watch-explain/*.*")


def cpu_kind() -> dict[str, str]:
    """The CPU's model name and the vector instructions torch's kernels use on it (AVX2, AVX512, ...):
    the same seed gives the same run bit for bit only on the same kind of CPU, because kernels for
    other instruction sets round differently and a long run's trajectory then drifts apart."""
    model = ""
    try:
        model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith("model name")), "")
    except OSError:
        pass
    try:
        import torch
        capability = str(torch.backends.cpu.get_cpu_capability())
    except (ImportError, AttributeError):
        capability = ""
    return {"cpu_model": model or platform.processor(), "cpu_capability": capability}


def folder_state(folder: Path, args: Any) -> bool:
    """Whether a run in ``folder`` continues from its checkpoint (True) or starts (False); reads, never
    writes.  A folder whose run ended (summary.json: finished, failed or unreadable) is refused unless
    ``--fresh`` says to start over, so that a finished run is never replaced by accident; ``--resume``
    without a checkpoint is refused.  Raises ``UsageError`` with one line naming the folder."""
    from runkeeper.checkpoint import CHECKPOINT_FILE
    from runkeeper.cli import UsageError
    folder = Path(folder)
    fresh = bool(getattr(args, "fresh", False))
    summary_path = folder / "summary.json"
    if summary_path.exists() and not fresh:
        try:
            status = json.loads(summary_path.read_text())
            status = status.get("status", "unknown") if isinstance(status, dict) else "unreadable"
        except (OSError, ValueError):
            status = "unreadable"
        if status == "finished":
            raise UsageError(f"--out: {folder} holds a finished run (summary.json); pass --fresh to start it "
                             "over, or choose another --out or --tag")
        kept = "; its last good checkpoint is kept" if (folder / CHECKPOINT_FILE).exists() else ""
        raise UsageError(f"--out: {folder} holds a run that ended with status {status!r} (see its "
                         f"summary.json{kept}); pass --fresh to start over")
    # the run's own files must be files: one that is a folder (or a socket...) would stop the start half
    # way, after the others were removed (a fresh start) or read (a continuation)
    for name in RUN_FILES + ("config.json",):
        path = folder / name
        if path.exists() and not path.is_file():
            raise UsageError(f"--out: {path} is not a file; move it away (the run keeps its files there)")
    # a checkpoint without summary.json is an interrupted run: continue it unless --fresh
    resuming = (folder / CHECKPOINT_FILE).is_file() and not fresh
    if getattr(args, "resume", False) and not resuming:
        raise UsageError(f"--resume: {folder} has no checkpoint to resume from")
    return resuming



def _log_steps(path: Path, fields: Sequence[str]) -> list[int]:
    """The steps of a log's rows (rows cut short by a kill skipped, as ``truncate_after`` does);
    ``UsageError`` naming the file and line for a header or a step that cannot be read."""
    from runkeeper.cli import UsageError
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise UsageError(f"--resume: {path} cannot be read ({type(exc).__name__}); start over with --fresh") from None
    if not rows or tuple(rows[0]) != tuple(fields):
        raise UsageError(f"--resume: {path} has the header {','.join(rows[0]) if rows else '(none)'!r}, expected "
                         f"{','.join(fields)!r}; start over with --fresh")
    steps = []
    for line, r in enumerate(rows[1:], start=2):
        if len(r) != len(fields):
            continue
        try:
            steps.append(int(r[0]))
        except ValueError:
            raise UsageError(f"--resume: {path} line {line}: the step {r[0]!r} is not a whole number; delete that "
                             "row, or start over with --fresh") from None
    return steps


def check_logs(folder: Path, step: int, run_state: dict, train_fields: Sequence[str]) -> None:
    """A continuation's logs against its checkpoint (taken at ``step``), read only: evals.csv must
    hold the evaluations the checkpoint counts, train.csv must exist, and every row's step must
    read; otherwise ``UsageError`` (one line), since the resumed run would finish with a curve
    that starts late or a log it cannot rewrite."""
    from runkeeper.cli import UsageError
    folder = Path(folder)
    expected = [int(s) for s, _ in run_state["eval_history"]]
    for name, fields in (("evals.csv", EVAL_FIELDS), ("train.csv", tuple(train_fields))):
        if not (folder / name).is_file():
            raise UsageError(f"--resume: {folder / name} is missing, but the checkpoint continues at step {step}; "
                             "restore it, or start over with --fresh")
        steps = _log_steps(folder / name, fields)
        if name == "evals.csv" and [s for s in steps if s <= step][:len(expected)] != expected:
            have = len([s for s in steps if s <= step])
            raise UsageError(f"--resume: {folder / name} holds {have} evaluations up to step {step} where the "
                             f"checkpoint counts {len(expected)}; restore it, or start over with --fresh")


def _rounded(x: float) -> float | None:
    """Seconds for summary.json: 3 decimals, or None where unknown (JSON has no NaN)."""
    return round(x, 3) if math.isfinite(x) else None

class Run:
    """The lifecycle of one training run: folder, logs, evaluation, early stopping, summary.

    An algorithm file calls, in order: ``Run(args, task)``, ``start()`` just before the first
    ``reset``, ``track(rewards, terminated, truncated, step)`` after every vector step,
    ``maybe_evaluate(step, policy, beta)`` whenever convenient, ``log(step, **metrics)`` for its
    losses, and ``finish(step)`` at the end.  ``should_stop`` turns True when early stopping fires.
    ``tracker`` (set by the Keeper under ``--track``) receives every row written.
    """

    tracker = None          # runkeeper.track.Tracker, or None
    _eval_postfix: dict = {}  # the progress bar's note on the last evaluation (replaced, never mutated)

    def __init__(self, args: Any, task, metrics: Sequence[str] = (), resuming: bool | None = None):
        self.args = args
        self.task = task
        self.total = int(args.total_steps)
        self.dir = run_dir(args.out, task.name, args.algo, args.seed, getattr(args, "tag", ""))
        # the Keeper decides (and checks the checkpoint) before it creates the Run; alone, the Run decides
        self.resuming = folder_state(self.dir, args) if resuming is None else resuming
        self.dir.mkdir(parents=True, exist_ok=True)
        if not self.resuming:               # only now, with every input checked: the old files go
            for name in RUN_FILES:
                (self.dir / name).unlink(missing_ok=True)
            for pattern in RUN_GLOBS:
                for old in self.dir.glob(pattern):
                    old.unlink()
        config = {"args": dataclasses.asdict(args) if dataclasses.is_dataclass(args) else vars(args),
                  "task": {"name": task.name, "gym_id": task.gym_id, "domain": task.domain,
                           "network": task.network, "note": task.note,
                           "predicates": list(task.predicate_names)},
                  "prior": prior_label(args), "versions": versions(), "git_commit": git_commit(),
                  "machine": {"node": platform.node(), "platform": platform.platform(),
                              "processor": platform.processor(), "cpus": os.cpu_count(), **cpu_kind()},
                  "command": sys.argv}
        write_json_atomic(self.dir / "config.json", config)
        self.evals = CsvLog(self.dir / "evals.csv", EVAL_FIELDS)
        self.train = CsvLog(self.dir / "train.csv", TRAIN_FIELDS + tuple(metrics))
        self.eval_every = int(args.eval_every)
        self.next_eval = 0
        self.eval_history: list[tuple[int, float]] = []
        self.stopper = EarlyStopper(max(1, int(args.patience_frac * self.total))) if args.early_stop else None
        self.should_stop = False
        self.early_stopped = False
        self.summary_written = False
        self._eval_envs = None
        self.t0 = None
        self._elapsed_before = 0.0      # wall-clock of earlier segments of a resumed run
        self.c0, self._cpu_before = None, 0.0   # the same in CPU seconds of this process
        self._last_step, self._last_time = 0, None
        self.sps = 0.0
        self.bar = None
        steps = planned_steps(args)[0] if hasattr(args, "num_envs") else self.total   # what the run will take
        if not args.quiet and not sys.stderr.isatty():     # a batch job's log: a plain line every 5%
            from runkeeper.track import PlainProgress
            self.bar = PlainProgress(steps, f"{args.algo} {task.name} s{args.seed}", sys.stderr)
        elif not args.quiet:
            from tqdm import tqdm
            self.bar = tqdm(total=steps, file=sys.stderr, unit="step", dynamic_ncols=True,
                            desc=f"{args.algo} {task.name} s{args.seed}")

    # ---- timing and training-episode statistics ---------------------------------------------
    def start(self) -> None:
        """Start the wall clock (Sec. IV-H: from the first reset to the final update)."""
        self.t0 = self._last_time = time.perf_counter()
        self.c0 = time.process_time()

    def elapsed(self) -> float:
        return self._elapsed_before + (time.perf_counter() - self.t0 if self.t0 is not None else 0.0)

    def cpu_elapsed(self) -> float:
        """CPU seconds of the run's process since the first reset (summed over resumed segments):
        what a run costs whatever else the machine is doing."""
        return self._cpu_before + (time.process_time() - self.c0 if self.c0 is not None else 0.0)

    # ---- checkpoint support ----------------------------------------------------------------
    def state_dict(self) -> dict:
        """What a checkpoint needs to continue the logs exactly where they stopped."""
        return {"next_eval": self.next_eval, "eval_history": list(self.eval_history),
                "stopper": None if self.stopper is None else vars(self.stopper).copy(), "elapsed": self.elapsed(),
                "cpu": self.cpu_elapsed(),
                "should_stop": self.should_stop, "early_stopped": self.early_stopped}

    def load_state_dict(self, state: dict, step: int) -> None:
        """Continue a run from a checkpoint taken at ``step``: the CSVs keep only rows up to it."""
        self.next_eval = state["next_eval"]
        self.eval_history = [tuple(x) for x in state["eval_history"]]
        if self.stopper is not None and state["stopper"] is not None:
            vars(self.stopper).update(state["stopper"])
        self.should_stop = state["should_stop"]                     # early stopping fired at the checkpoint
        self.early_stopped = state["early_stopped"]
        self._elapsed_before = state["elapsed"]
        self._cpu_before = state["cpu"]
        for log in (self.evals, self.train):
            log.truncate_after(step)
        self._last_step = step
        if self.bar is not None:
            self.bar.update(step - self.bar.n)

    def track(self, rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, step: int,
              info: dict | None = None) -> bool:
        """Log every training episode that ended at this vector step to train.csv, with the return
        and length gymnasium's ``RecordEpisodeStatistics`` put in its final info (the env reward
        before shaping, native on Atari; an env made without it is not logged).  Returns whether
        sub-env 0's episode ended (the audit trail's episode boundary)."""
        done = np.logical_or(terminated, truncated)
        ended0 = False
        if done.any():
            final = (info or {}).get("final_info", {})
            stats, has = final.get("episode"), final.get("_episode")
            for i in np.nonzero(done)[0]:
                if stats is not None and has[i]:
                    ret, length = float(stats["r"][i]), int(stats["l"][i])
                    self.train.row(step=step, episode_return=ret, episode_length=length, sps=round(self.sps, 1))
                    if self.tracker is not None:
                        self.tracker.episode(step, ret, length)
            ended0 = bool(done[0])
        self._progress(step)
        return ended0

    def log(self, step: int, **metrics: float) -> None:
        """One row of algorithm metrics (losses, KL, ...) in train.csv."""
        self.train.row(step=step, sps=round(self.sps, 1), **metrics)
        if self.tracker is not None:
            self.tracker.metrics(step, self.sps, metrics)

    def _progress(self, step: int, force: bool = False) -> None:
        now = time.perf_counter()
        if self._last_time is not None and (force or now - self._last_time > 1.0):
            self.sps = (step - self._last_step) / max(now - self._last_time, 1e-9)
            if self.bar is not None:
                self.bar.update(step - self.bar.n)
                self.bar.set_postfix(sps=f"{self.sps:.0f}", **self._eval_postfix, refresh=False)
            self._last_step, self._last_time = step, now

    # ---- evaluation ------------------------------------------------------------------------
    def eval_due(self, step: int) -> bool:
        return step >= self.next_eval

    def maybe_evaluate(self, step: int, policy: Callable[[np.ndarray], np.ndarray], beta: float = 0.0,
                       force: bool = False) -> bool:
        """Evaluate when the schedule says so (or now, with ``force``); returns True if it did."""
        if not (force or self.eval_due(step)):
            return False
        while self.next_eval <= step:
            self.next_eval += self.eval_every
        t0 = time.perf_counter()
        returns, eval_steps = self.evaluate(policy, step)
        eval_s = time.perf_counter() - t0
        mean, std = float(np.mean(returns)), float(np.std(returns))
        self.evals.row(step=step, return_mean=mean, return_std=std, episodes=len(returns),
                       beta=beta, wall_s=round(self.elapsed(), 3), eval_steps=eval_steps, eval_s=round(eval_s, 3))
        self.eval_history.append((step, mean))
        if self.tracker is not None:
            self.tracker.evaluation(step, mean, std, eval_steps, eval_s)
        # what the last evaluation scored and cost, shown until the next one
        self._eval_postfix = {"eval": f"{mean:.2f}", "beta": f"{beta:.3f}", "eval_steps": eval_steps,
                              "eval_s": f"{eval_s:.1f}"}
        if self.bar is not None:
            self.bar.set_postfix(sps=f"{self.sps:.0f}", **self._eval_postfix, refresh=False)
        if (self.stopper is not None and self.stopper.update(step, mean) and step < self.total
                and step >= self.args.early_stop_after * self.total):
            self.should_stop = self.early_stopped = True
        return True

    def evaluate(self, policy: Callable[[np.ndarray], np.ndarray], step: int = 0) -> tuple[list[float], int]:
        """``eval_episodes`` episodes, one per env of a vector env, each from its own seed; returns
        their returns and the env steps simulated.  With ``--capture-video`` the first episode is
        recorded (runkeeper/track.py: ``video_env``)."""
        import gymnasium as gym
        n = int(self.args.eval_episodes)
        video = getattr(self.args, "capture_video", False)
        if self._eval_envs is None:
            fns = [lambda: self.task.make_env(train=False, with_predicates=False) for _ in range(n)]
            if video:
                from runkeeper.track import video_env
                fns[0] = lambda: video_env(self.task.make_env(train=False, with_predicates=False), self.dir / "videos")
            self._eval_envs = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        envs = self._eval_envs
        if video:
            envs.envs[0].arm(f"eval-step{step}")     # record the episode that the reset below starts
        obs, _ = envs.reset(seed=self.args.seed + EVAL_SEED_OFFSET)
        returns = np.zeros(n)
        running = np.ones(n, dtype=bool)
        calls = 0
        while running.any():
            action = policy(obs)
            obs, reward, terminated, truncated, _ = envs.step(action)
            calls += 1
            returns += np.where(running, reward, 0.0)
            running &= ~np.logical_or(terminated, truncated)
        return returns.tolist(), calls * n

    def final_evaluate(self, step: int, policy: Callable[[np.ndarray], np.ndarray], beta: float = 0.0) -> None:
        """Evaluate the final policy unless an evaluation at this very step exists already."""
        if not self.eval_history or self.eval_history[-1][0] != step:
            self.maybe_evaluate(step, policy, beta, force=True)

    # ---- the end ---------------------------------------------------------------------------
    def finish(self, step: int, status: str = "finished", reason: str = "", **extra: Any) -> dict:
        """Close the logs and write summary.json atomically (the mark of a finished run).

        For a failed run, an error writing the logs' last bytes or summary.json itself (a full disk)
        is not raised: ``summary_written`` then says False and the caller says so."""
        wall = self.elapsed()
        self._progress(step, force=True)
        evals = [m for _, m in self.eval_history]
        summary = {"status": status, "reason": reason, "final_score": float(np.mean(evals[-5:])) if evals else None,
                   "budget": self.total, "budget_used": int(step), "early_stopped": self.early_stopped,
                   "wall_s": round(wall, 3), "cpu_s": _rounded(self.cpu_elapsed()), "evaluations": len(evals),
                   "algo": self.args.algo,
                   "task": self.task.name, "seed": self.args.seed, **extra}
        strict = status == "finished"
        self.close(strict)
        try:
            write_json_atomic(self.dir / "summary.json", summary)
            self.summary_written = True
        except OSError:
            self.summary_written = False
            if strict:
                raise
        return summary

    def close(self, strict: bool = True) -> None:
        """Close the logs, the evaluation envs and the progress bar (again: nothing happens).  With
        ``strict`` False an error flushing a log (a full disk) is ignored: the run is failing already."""
        for log in (self.evals, self.train):
            try:
                log.close()
            except OSError:
                if strict:
                    raise
        if self._eval_envs is not None:
            self._eval_envs.close()
        if self.tracker is not None:
            self.tracker.close()
            self._eval_envs = None
        if self.bar is not None:
            self.bar.close()
