"""The Keeper: one object per training run for everything the paper's pseudocode does not describe.

An algorithm file creates it once, after its networks, and calls it in a few marked one-liners:

    keeper = Keeper(args, task, envs, parts={"agent": agent, "optimizer": opt, "hook": hook},
                    metrics=METRICS, rngs={"replay": rng_replay}, hook=hook)
    if keeper.resuming:  state = keeper.resume()          # the loop's saved variables
    ...
    keeper.track(reward, terminated, truncated, step, info)  # training-episode statistics
    keeper.check(step, loss=loss, gradient_norm=g)         # the non-finite guard
    keeper.maybe_evaluate(step, policy, beta_t)            # evaluation (and early stopping)
    keeper.maybe_save(step, obs=obs, ...)                  # checkpoint when due or on SIGTERM/SIGINT
    return keeper.finish(step, policy)                     # last evaluation, summary.json

What it holds: the run folder and its logs (``runkeeper.runlog.Run``), the audit trail of Sec. III-D
(``keeper.audit``, ``runkeeper.audit.Audit``), checkpoints with resumption, the signal handler and
the non-finite guard.

The order at start is what keeps a run folder from damage: the room on ``--out`` (a checkpoint
already in the folder counts as one of the two it must hold); the folder's state, read only (a
finished or failed run is refused unless ``--fresh``, and so is a run file that is not a file); the
folder's lock (``.lock``, one process per folder); for a continuation, checkpoint.pt verified (its
sha256), read and its settings compared, and the logs held against it (``runlog.check_logs``:
evals.csv must hold the evaluations the checkpoint counts); the stale ``.*.tmp`` files of a writer
killed mid-write removed; and only then the Run, which deletes old files (a fresh start) and writes
config.json.  run.py has checked the arguments and the env before.

Checkpoints (``checkpoint.pt``, written atomically behind a checksum header) carry every part's
``state_dict`` (networks, optimisers, the HP hook's normaliser and memory, replay buffers, running
normalisers), the global random generators and the named numpy generators in ``rngs``, the pickled
envs where they can be restored exactly, the logs' state, the audit trail's length and whatever
loop variables the algorithm passes to ``maybe_save``.  A continuation must use the same arguments
except those in ``RESUME_FREE``; it restores the random state last, so nothing drawn before it
shifts the stream, and so continues bit for bit where the envs can be saved (classic control,
MiniGrid, Sokoban).  ALE, Box2D and procgen envs cannot: their episodes restart, seeded with
``seed + step``.
"""
from __future__ import annotations

import dataclasses
import errno
import math
import signal
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn as nn

from hp_hr.potential import PredicateError, vector_phi
from runkeeper.audit import Audit
from runkeeper.checkpoint import (CHECKPOINT_FILE, CheckpointError, NonFiniteError, SignalFlag, check_finite,
                                  check_output_dir, env_state, load_checkpoint, rng_state, save_checkpoint,
                                  set_env_state, set_rng_state)
from runkeeper.cli import UsageError, same_setting
from runkeeper.files import FolderBusy, FolderLock, remove_stale_temporaries
from runkeeper.runlog import TRAIN_FIELDS, Run, check_logs, folder_state, run_dir
from runkeeper.watch import networks, save_model

CHECKPOINT_FORMAT = 3          # 3: episode statistics in the envs (RecordEpisodeStatistics), evals.csv 8 columns
#: arguments a continuation may change: they alter nothing that is computed
RESUME_FREE = ("resume", "fresh", "quiet", "device", "threads", "checkpoint_every", "out", "audit", "audit_records",
               "track", "capture_video", "fast_prior")
LOG_BYTES = 64 * 2 ** 20
#: what stops a run during training and marks it failed (summary.json, exit 1): a non-finite number,
#: predicates that break their contract after the first observation, a disk that fills up (a failed
#: checkpoint write is an OSError too: ``save_checkpoint`` turns torch's RuntimeError into one)
RUN_FAILURES = (NonFiniteError, PredicateError, OSError)


def failure_text(exc: BaseException, step: int) -> str:
    """One line for the reason of a failed run (summary.json's ``reason``)."""
    if isinstance(exc, NonFiniteError):
        return str(exc)
    if isinstance(exc, OSError):
        if exc.errno == errno.ENOSPC:
            return f"no space left on the disk (OSError errno 28) at step {step}"
        where = f" ({exc.filename})" if exc.filename else ""
        return f"{type(exc).__name__}: {exc.strerror or exc}{where} at step {step}"
    return f"{exc} (at step {step})"


def part_bytes(part: Any, total_steps: int) -> int:
    """Bytes a part takes in a checkpoint: a network with Adam's two moments, or what the part reports."""
    if isinstance(part, nn.Module):
        return 3 * sum(p.numel() * p.element_size() for p in part.parameters())
    if hasattr(part, "checkpoint_bytes"):
        return int(part.checkpoint_bytes(total_steps))
    return 0


class Keeper:
    """Run-keeping for one training run (see the module docstring)."""

    def __init__(self, args, task, envs, parts: dict[str, Any], metrics=(), rngs: dict | None = None,
                 hook=None, candidates: int = 0):
        self.args, self.task, self.envs = args, task, envs
        from runkeeper.track import check_capture, tracker_for
        backends = tracker_for(args)                      # --track: refused now if unknown or not installed
        check_capture(args, task)                         # --capture-video: the task must render, moviepy installed
        self.parts = {k: v for k, v in parts.items() if v is not None}
        self.rngs = dict(rngs or {})
        # fail now, not hours later: --out must be writable and hold two checkpoints and the logs; a
        # checkpoint already in the run folder is one of the two (the next write replaces it)
        folder = run_dir(args.out, task.name, args.algo, args.seed, getattr(args, "tag", ""))
        needed = sum(part_bytes(p, args.total_steps) for p in self.parts.values())
        old = folder / CHECKPOINT_FILE
        held = min(old.stat().st_size, needed) if old.is_file() else 0
        try:
            check_output_dir(args.out, (2 * needed - held if args.checkpoint_every > 0 else 0) + LOG_BYTES)
        except OSError as exc:                                    # PermissionError included
            raise UsageError(str(exc)) from None
        # the run folder: read first (a finished or failed run is refused, nothing is touched), then
        # locked against a second process, read again, and a continuation's settings compared with
        # the checkpoint's; only then does the Run delete old files and write config.json
        folder_state(folder, args)
        try:
            self.lock = FolderLock(folder)
        except FolderBusy as exc:
            raise UsageError(f"--out: {exc}; wait for that run to end or stop it (a lock whose process is "
                             "gone is taken over)") from None
        try:
            resuming = folder_state(folder, args)
            self._ckpt = self._read_checkpoint(folder) if resuming else None
            if resuming:                                          # the logs must be the checkpoint's
                check_logs(folder, self._ckpt["step"], self._ckpt["run"], TRAIN_FIELDS + tuple(metrics))
            remove_stale_temporaries(folder)                      # left by a process killed mid-write
            self.run = Run(args, task, metrics=metrics, resuming=resuming)
            self.audit = Audit(args, self.run.dir, task, envs, hook, resume=resuming, candidates=candidates)
        except BaseException:
            self.lock.release()
            raise
        if backends:
            from runkeeper.track import Tracker
            self.run.tracker = Tracker(self.run.dir, args, task, backends, resume=self.run.resuming)
            self.audit.log.tally = self.run.tracker.audit_record      # hp/<sub-score>, hr/<predicate> means
        self.every = int(args.checkpoint_every)
        self.next_save = self.every if self.every > 0 else math.inf
        self.saved_step: int | None = None
        self.flag = SignalFlag()

    # ---- the run log (runkeeper.runlog.Run) ------------------------------------------------
    @property
    def resuming(self) -> bool:
        return self.run.resuming

    @property
    def should_stop(self) -> bool:
        return self.run.should_stop

    @property
    def dir(self):
        return self.run.dir

    def track(self, rewards, terminated, truncated, step: int, info: dict | None = None) -> None:
        """Training-episode statistics (train.csv) from the step's ``info``; tells the audit trail
        when sub-env 0's episode ended (its traced episodes, runkeeper/audit.py)."""
        if self.run.track(rewards, terminated, truncated, step, info):
            self.audit.episode_end(step)

    def log(self, step: int, **metrics) -> None:
        self.run.log(step, **metrics)

    def eval_due(self, step: int) -> bool:
        return self.run.eval_due(step)

    def maybe_evaluate(self, step: int, policy: Callable, beta: float = 0.0) -> bool:
        """Evaluate when due; the parameters are checked first (a NaN weight must not be evaluated)."""
        if not self.run.eval_due(step):
            return False
        self.check_parameters(step)
        return self.run.maybe_evaluate(step, policy, beta)

    # ---- the non-finite guard --------------------------------------------------------------
    def check(self, step: int, **quantities) -> None:
        """Raise ``NonFiniteError`` naming the first quantity (loss, gradient norm, observation ...)
        that holds a NaN or inf; integer data (uint8 images) cannot and is skipped."""
        for name, value in quantities.items():
            floating = value.is_floating_point() if isinstance(value, torch.Tensor) else \
                np.asarray(value).dtype.kind == "f"
            if floating:
                check_finite(name.replace("_", " "), value, step)

    def check_parameters(self, step: int) -> None:
        for name, part in self.parts.items():
            if isinstance(part, nn.Module):
                for pname, p in part.named_parameters():
                    if not torch.isfinite(p).all():
                        raise NonFiniteError(f"non-finite {name} parameter {pname} at step {step}")

    # ---- checkpoints -----------------------------------------------------------------------
    def maybe_save(self, step: int, **loop) -> None:
        """Write checkpoint.pt when ``--checkpoint-every`` says so or a signal arrived, with the loop
        variables the continuation needs.  After a signal the process ends with status 128 + signum
        and no summary.json: the run is unfinished, not failed, and the same command continues it."""
        if step < self.next_save and not self.flag.requested:
            return
        self.check_parameters(step)                       # a bad checkpoint must never replace a good one
        while self.next_save <= step:
            self.next_save += self.every
        if self.every > 0:
            save_checkpoint(self.run.dir, {
                "format": CHECKPOINT_FORMAT, "args": self._fingerprint(self.args), "step": step,
                "parts": {k: v.state_dict() for k, v in self.parts.items()}, "rng": rng_state(),
                "rngs": {k: g.bit_generator.state for k, g in self.rngs.items()},
                "envs": env_state(self.envs), "run": self.run.state_dict(), "loop": loop,
                "next_save": self.next_save, "audit": self.audit.state_dict(),
                "nets": networks(self.parts)})                # for run.py --watch (runkeeper/watch.py)
            self.saved_step = step
        if self.flag.requested:
            saved = (f"checkpoint saved in {self.run.dir}; run the same command again to resume (--fresh starts "
                     "over)" if self.every > 0 else "no checkpoint (--checkpoint-every 0): the same command starts over")
            print(f"run.py: {signal.Signals(self.flag.signum).name} at step {step}: {saved}", file=sys.stderr)
            self.close()
            self.envs.close()
            raise SystemExit(128 + self.flag.signum)

    def _read_checkpoint(self, folder: Path) -> dict:
        """checkpoint.pt, read and compared with this run's arguments before anything is written."""
        path = folder / "checkpoint.pt"
        try:      # to the CPU, where RNG states must be; each part's load_state_dict moves it to its device
            ckpt = load_checkpoint(folder, "cpu")
        except CheckpointError as exc:                    # zeroed, cut short, changed, no checksum header
            raise UsageError(f"--resume: {path} cannot be read ({exc}); start over with --fresh") from None
        except Exception as exc:                          # noqa: BLE001 -- intact bytes that do not unpickle
            raise UsageError(f"--resume: {path} cannot be read ({type(exc).__name__}); start over with --fresh") from None
        readable = isinstance(ckpt, dict) and isinstance(ckpt.get("args"), dict)
        if not readable or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise UsageError(f"--resume: {path} was written by another version of this code (checkpoint "
                             "format differs); start over with --fresh")
        diff = self.differing_settings(self.args, ckpt["args"])
        if diff:
            flags = ", ".join(f"--{k.replace('_', '-')} {old!r} (now {new!r})" for k, old, new in diff)
            raise UsageError(f"--resume: the checkpoint in {folder} was made with {flags}; use the same "
                             "arguments, or --fresh to start over")
        return ckpt

    @classmethod
    def differing_settings(cls, args, saved: dict) -> list[tuple[str, object, object]]:
        """(name, saved, now) for each argument outside ``RESUME_FREE`` that differs from a checkpoint's;
        an argument the checkpoint does not know (added to the code since) must be at its default."""
        mine = cls._fingerprint(args)
        defaults = {f.name: f.default for f in dataclasses.fields(args)}
        return [(k, saved.get(k, defaults.get(k)), mine[k]) for k in sorted(mine)
                if not same_setting(k, saved.get(k, defaults.get(k)), mine[k])]

    def resume(self) -> dict:
        """Load checkpoint.pt (read and checked when the Keeper was made) into every part, generator,
        env and log; return the loop variables saved with it (and ``step``).  Where the envs cannot be
        restored, their episodes restart and the returned ``obs``, ``info`` and ``phi_s`` are the new
        episodes' first."""
        ckpt, self._ckpt = self._ckpt, None
        for k, part in self.parts.items():
            part.load_state_dict(ckpt["parts"][k])
        for k, g in self.rngs.items():
            g.bit_generator.state = ckpt["rngs"][k]
        loop, step = dict(ckpt["loop"]), ckpt["step"]
        run_state = ckpt["run"]
        restarted = not set_env_state(self.envs, ckpt["envs"])
        if restarted:
            print(f"note: the envs of {self.task.name} cannot be saved; resuming at step {step} with freshly "
                  "reset episodes (the continuation is not bit-identical)", file=sys.stderr)
            self.envs.action_space.seed(self.args.seed + step)
            loop["obs"], loop["info"] = self.envs.reset(seed=self.args.seed + step)
            loop["phi_s"] = vector_phi(loop["info"], self.envs.num_envs)
        self.run.load_state_dict(run_state, step)       # (the cut episodes above are not logged)
        self.next_save, self.saved_step = ckpt["next_save"], step
        self.audit.load_state_dict(ckpt["audit"], step)
        if restarted:
            self.audit.episode_end(step)                  # a traced episode is cut here
        if self.run.tracker is not None:
            self.run.tracker.purge_step = step + 1        # TensorBoard drops the events after it (train.csv keeps <= step)
        set_rng_state(ckpt["rng"])                        # last: nothing above may draw after it
        return {**loop, "step": step}

    @staticmethod
    def _fingerprint(args) -> dict:
        return {k: v for k, v in dataclasses.asdict(args).items() if k not in RESUME_FREE}

    # ---- the end ---------------------------------------------------------------------------
    def finish(self, step: int, policy: Callable, beta: float = 0.0, **extra) -> dict:
        """Check the final parameters, evaluate the final policy (unless done at this step) and write
        summary.json; returns the summary with ``run_dir``."""
        self.check_parameters(step)
        self.run.final_evaluate(step, policy, beta)
        save_model(self.run.dir, networks(self.parts), step, self.args.algo, self.task.name)   # model.pt, for --watch
        return {**self.run.finish(step, **extra), "run_dir": str(self.run.dir)}

    def fail(self, exc: BaseException, step: int, **extra) -> dict:
        """Stop on one of ``RUN_FAILURES``: summary.json says failed (naming the reason and the step)
        if it can still be written; the last good checkpoint stays.  One line on stderr."""
        what = failure_text(exc, step)
        summary = self.run.finish(step, status="failed", reason=what, **extra)
        marked = "summary.json marks it failed" if self.run.summary_written else \
            "summary.json could not be written either"
        kept = (f"the last good checkpoint (step {self.saved_step}) stays in {self.run.dir}"
                if self.saved_step is not None else "no checkpoint was written before it")
        print(f"run.py: error: {what}; the run stopped and {marked}; {kept}", file=sys.stderr)
        return {**summary, "run_dir": str(self.run.dir)}

    def close(self) -> None:
        """Restore the signal handlers, close the audit trail, give the folder's lock back (twice: no-op)."""
        self.flag.restore()
        try:
            self.audit.close()
        except OSError:                                   # its last bytes on a full disk: a bounded sample
            pass
        if self.run.tracker is not None:
            self.run.tracker.close()
        self.lock.release()

