"""Executing a grid: each run its own ``run.py`` process, started by a pool of ``--workers``
threads (local backend) or as a Ray task with one CPU (``--backend ray``; one GPU too when the
flags say ``--device cuda``), skipped when finished (protocol/jobs.py), priced against ``--hours``
(protocol/cost.py), its outcome recorded in the grid's manifest.

The runs write their output to files, not to pipes: a grid that dies leaves its runs going (they
finish; the next grid skips them, or is refused by a folder's lock while one still runs).  SIGINT
(Ctrl-C), SIGTERM or SIGHUP to a local grid stops each running run with a checkpoint, starts no
queued run, and ends the grid with 128 + the signal's number; the same command continues them.
"""
from __future__ import annotations

import concurrent.futures as cf
import datetime as _dt
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

from protocol import cost
from protocol.jobs import REPO, RUN_PY, Job, _dedupe, _registry, done_status, flag_values
from runkeeper.cli import UsageError
from runkeeper.files import write_json_atomic
from runkeeper.runlog import git_commit, versions

RAY_PIN = "ray==2.61.0"


@dataclass
class Outcome:
    job: Job
    status: str              # finished | skipped | failed | deferred (--hours: left for the next grid)
    rc: int | None = None
    wall_s: float = 0.0
    error: str = ""
    log: str = ""


def _tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


#: the runs this grid process has started and not yet seen end, with their labels (a signal to the
#: grid reaches them)
_RUNNING: dict[subprocess.Popen, str] = {}
_RUNNING_LOCK = threading.Lock()
#: the runs of the local pool that no worker has taken up yet (what a stopped grid leaves queued)
_QUEUED = [0]
#: set (under the lock) when the grid is being stopped: no run starts after that
_STOPPING = threading.Event()
STOPPED_RC = -1                           # execute_command's return code for a run it did not start


def execute_command(cmd: list[str], cwd: str, env: dict[str, str] | None = None,
                    label: str = "") -> tuple[int, str, str, float]:
    """Run one command; (returncode, stdout, stderr, seconds).  Also the body of the Ray task.
    The run writes its output to files, not to a pipe: if the grid dies, the run is not killed by
    a broken pipe at its next print but finishes (or is stopped by the signal the grid passes on)."""
    import tempfile
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        with _RUNNING_LOCK:               # checked and started under the lock the stopping grid takes
            if _STOPPING.is_set():
                return STOPPED_RC, "", "not started: the grid was stopped", 0.0
            proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
            _RUNNING[proc] = label or " ".join(cmd)
        try:
            rc = proc.wait()
        finally:
            with _RUNNING_LOCK:
                _RUNNING.pop(proc, None)
        out.seek(0)
        err.seek(0)
        return rc, out.read(), err.read(), time.perf_counter() - t0


def _pass_signal_on(signum: int, frame: Any) -> None:
    """SIGINT (Ctrl-C), SIGTERM or SIGHUP to the grid: each running run gets SIGTERM, checkpoints and
    stops unfinished, no queued run starts (the same grid command continues them all); the grid
    names the runs it interrupted and ends with 128 + signum, without a traceback."""
    with _RUNNING_LOCK:
        _STOPPING.set()                   # a worker thread must not start the next queued run now
        procs = dict(_RUNNING)
        queued = _QUEUED[0]
    for proc in procs:
        try:
            proc.send_signal(signal.SIGTERM)
        except OSError:
            pass
    for proc in procs:
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
    try:
        sys.stdout.flush()                # the progress lines so far (os._exit flushes nothing)
    except (OSError, RuntimeError, ValueError):
        pass
    print(f"grid: {signal.Signals(signum).name}: {len(procs)} running run(s) stopped with a checkpoint; "
          "the same command continues them"
          + "".join(f"\n  interrupted (resumable): {label}" for label in procs.values())
          + (f"\n  not started: {queued} queued run(s)" if queued else ""), file=sys.stderr, flush=True)
    os._exit(128 + signum)


def _log_path(out: Path, job: Job) -> Path:
    d = out / "_grid" / "logs"
    d.mkdir(parents=True, exist_ok=True)
    return d / f"{job.task.replace('/', '_')}__{job.method}__seed{job.seed}.log"


def _record(out: Path, job: Job, rc: int, stdout: str, stderr: str, wall: float) -> Outcome:
    log = _log_path(out, job)
    log.write_text(f"$ {' '.join(job.command(out))}\n--- stdout\n{stdout}\n--- stderr\n{stderr}")
    finished = (job.folder(out) / "summary.json").exists()
    if rc == 0 and finished:
        return Outcome(job, "finished", rc, wall, log=str(log))
    why = _tail(stderr) or _tail(stdout) or ("no summary.json written" if rc == 0 else f"exit status {rc}")
    return Outcome(job, "failed", rc, wall, error=why, log=str(log))


def _uses_gpu(job: Job) -> bool:
    return str(flag_values(job.flags).get("device", "cpu")).startswith("cuda")


class TimeLimit:
    """``--hours H``: a run starts only if its estimated CPU time ends within H hours of the grid's
    start, so that a batch job's time limit (or a machine's) does not cut runs off halfway; the runs
    left over are "deferred" and the same command starts them later.  One run per core makes a
    run's wall-clock about its CPU time.  A run is priced when a worker is about to start it, as
    the dry run prices it (protocol/cost.py: its method's finished runs, speeds.json, the share a
    checkpointed run has left), so each finished run sharpens the estimate of the next; a run that
    nothing prices starts.  Holds only plain data, so that Ray can send it to its workers."""

    def __init__(self, hours: float, out: str | Path, clock=time.time):
        self.ends_at = clock() + hours * 3600.0
        self.out, self.clock = Path(out), clock

    def cost_s(self, job: Job) -> float:
        """CPU seconds the job still needs; the finished runs of its method in ``out`` give the rate."""
        try:
            tasks = {job.task: _registry().get_task(job.task)}
        except Exception:                     # unknown task: nothing prices it
            return math.nan
        _, priced = cost.price([job], tasks, self.out, lambda j: done_status(j, self.out)[0])
        return priced.get(job, (math.nan, ""))[0]

    def fits(self, job: Job) -> bool:
        c = self.cost_s(job)
        return not math.isfinite(c) or self.clock() + c <= self.ends_at


DEFERRED = "deferred"                     # _unless_done's answer for a run --hours leaves for later


def _unless_done(job: Job, out: Path, entry: Path, env: dict[str, str], limit: TimeLimit | None = None):
    """Run the job, unless its run has been finished since the grid planned it (by another grid
    or a hand-started run into the same folder): then None, and the job counts as skipped; or
    unless it would not end within ``limit``: then DEFERRED."""
    with _RUNNING_LOCK:
        _QUEUED[0] = max(0, _QUEUED[0] - 1)
    if done_status(job, out)[0]:
        return None
    if limit is not None and not limit.fits(job):
        return DEFERRED
    return execute_command(job.command(out, entry), str(REPO), env, job.label())


def _outcome(out: Path, job: Job, got) -> Outcome:
    if got is None:
        return Outcome(job, "skipped")
    if isinstance(got, str):                  # DEFERRED (a copy of it, from a Ray worker)
        return Outcome(job, "deferred", error="would not end within --hours")
    return _record(out, job, *got)


def run_local(jobs: Sequence[Job], out: Path, workers: int, entry: Path, report=print,
              limit: TimeLimit | None = None) -> list[Outcome]:
    outcomes: list[Outcome] = []
    env = _child_env()
    _QUEUED[0] = len(jobs)
    with cf.ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futs = {pool.submit(_unless_done, j, out, entry, env, limit): j for j in jobs}
        for k, fut in enumerate(cf.as_completed(futs), 1):
            job = futs[fut]
            try:
                o = _outcome(out, job, fut.result())
            except Exception as exc:          # could not even start the process
                o = Outcome(job, "failed", None, 0.0, error=repr(exc))
            outcomes.append(o)
            report(_progress_line(k, len(jobs), o, out, _eta_s(outcomes, len(jobs), workers)))
    return outcomes


def run_ray(jobs: Sequence[Job], out: Path, workers: int, entry: Path, address: str | None,
            report=print, limit: TimeLimit | None = None) -> list[Outcome]:
    """Each run is a Ray task with one CPU (and one GPU with --device cuda).  On a multi-node cluster
    the repository must sit at the same path on every node and --out on a shared filesystem."""
    try:
        import ray
    except ImportError:
        raise UsageError(f"--backend ray: the 'ray' package is missing; pip install {RAY_PIN}") from None
    if not ray.is_initialized():
        # the task function lives in this module: Ray's workers must be able to import hp_hr
        ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False,
                 log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    task = ray.remote(_unless_done)           # on the worker: skipped if finished meanwhile, else run
    env = _child_env()
    refs = {}
    for j in jobs:
        ref = task.options(num_cpus=1, num_gpus=1 if _uses_gpu(j) else 0).remote(j, out, entry, env, limit)
        refs[ref] = j
    outcomes: list[Outcome] = []
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        job = refs[ready[0]]
        try:
            o = _outcome(out, job, ray.get(ready[0]))
        except Exception as exc:              # the task itself died (node lost, ...)
            o = Outcome(job, "failed", None, 0.0, error=repr(exc))
        outcomes.append(o)
        report(_progress_line(len(outcomes), len(jobs), o, out, _eta_s(outcomes, len(jobs), workers)))
    return outcomes


def _final_score(out: Path, job: Job) -> str:
    """A finished run's final score from its summary.json, '' where it cannot be read."""
    try:
        score = json.loads((job.folder(out) / "summary.json").read_text()).get("final_score")
    except (OSError, ValueError, AttributeError):
        return ""
    return f"{score:.4g}" if isinstance(score, (int, float)) else ""


def _eta_s(outcomes: Sequence[Outcome], n: int, workers: int) -> float | None:
    """The time left: the runs not yet done times the mean wall time of those that ran, over the
    workers; None before any run has run (skipped and deferred runs took no time)."""
    ran = [o.wall_s for o in outcomes if o.status in ("finished", "failed") and o.wall_s > 0]
    if not ran:
        return None
    return (n - len(outcomes)) * (sum(ran) / len(ran)) / max(1, workers)


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def _progress_line(k: int, n: int, o: Outcome, out: Path | None = None, eta_s: float | None = None) -> str:
    head = f"[{k}/{n}] {o.status:<8} {o.job.label()} ({o.wall_s:.1f} s)"
    if o.status == "finished" and out is not None and (score := _final_score(out, o.job)):
        head += f", final score {score}"
    if eta_s is not None and k < n:
        head += f"; about {_clock(eta_s)} left"
    if o.status == "failed":
        head += "\n    " + o.error.replace("\n", "\n    ") + f"\n    full log: {o.log}"
    return head


class GpuSampler:
    """Where ``nvidia-smi`` exists, sample GPU utilisation every 60 s (Sec. IV-H) into
    ``<out>/_grid/gpu_samples.csv`` and integrate GPU-hours (busy GPUs x interval)."""

    def __init__(self, out: Path, interval: float = 60.0):
        self.exe = shutil.which("nvidia-smi")
        self.path = out / "_grid" / "gpu_samples.csv"
        self.interval = interval
        self.gpu_hours = 0.0
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        if self.exe:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()
        return self

    def _loop(self):
        with open(self.path, "a") as fh:
            while not self._stop.wait(self.interval):
                try:
                    res = subprocess.run([self.exe, "--query-gpu=index,utilization.gpu,memory.used",
                                          "--format=csv,noheader,nounits"], capture_output=True, text=True, timeout=20)
                except (OSError, subprocess.SubprocessError):
                    continue
                now = time.time()
                for line in res.stdout.strip().splitlines():
                    fh.write(f"{now:.0f},{line.replace(' ', '')}\n")
                    try:
                        if float(line.split(",")[1]) > 0:
                            self.gpu_hours += self.interval / 3600
                    except (IndexError, ValueError):
                        pass
                fh.flush()

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=5)

    def summary(self) -> dict:
        if not self.exe:
            return {"gpu": "no GPU (nvidia-smi not found): GPU-hours not measured"}
        return {"gpu": "sampled with nvidia-smi every 60 s", "gpu_hours": round(self.gpu_hours, 4),
                "samples": str(self.path)}


def _manifest(out: Path, argv: Sequence[str], info: dict, outcomes: Sequence[Outcome], started: str) -> dict:
    return {"command": [sys.executable, str(RUN_PY)] + list(argv), "started": started,
            "ended": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "versions": versions(), "git_commit": git_commit(),
            "machine": {"node": platform.node(), "platform": platform.platform(), "cpus": os.cpu_count()},
            **info,
            "counts": {s: sum(o.status == s for o in outcomes) for s in ("finished", "skipped", "failed", "deferred")},
            "runs": [{**asdict(o.job), "folder": str(o.job.folder(out)), "status": o.status, "rc": o.rc,
                      "wall_s": round(o.wall_s, 3), "error": o.error, "log": o.log} for o in outcomes]}


def run_grid(jobs: Sequence[Job], out: str | Path, workers: int = 1, backend: str = "local",
             ray_address: str | None = None, entry: str | Path = RUN_PY, argv: Sequence[str] = (),
             info: dict | None = None, report=print, hours: float = 0.0) -> list[Outcome]:
    """Skip finished runs, execute the rest (with ``hours``, only those that end within them:
    TimeLimit), write the manifest; returns every job's outcome."""
    out = Path(out).resolve()          # the runs start in the repository root, not in the caller's folder
    out.mkdir(parents=True, exist_ok=True)
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    todo, outcomes = [], []
    for j in _dedupe(jobs):
        done, why = done_status(j, out)
        if done:
            outcomes.append(Outcome(j, "skipped"))
        elif why.startswith(("config changed", "unreadable", "failed earlier")):
            # start over: a checkpoint left there belongs to the old configuration or to a run that
            # failed (run.py refuses a folder that holds a finished or failed run unless --fresh)
            report(f"re-running {j.label()} from scratch: {why}")
            todo.append(Job(j.algo, j.task, j.seed, j.tag, j.flags + ("--fresh",)))
        else:
            # killed or crashed: run.py continues from the folder's checkpoint if there is one
            todo.append(j)
    limit = TimeLimit(hours, out) if hours else None
    report(f"grid: {len(outcomes) + len(todo)} runs, {len(outcomes)} already finished, {len(todo)} to run "
           f"({backend}, {workers} worker{'s' * (workers != 1)}) -> {out}"
           + (f"; only runs that end within {hours:g} h start" if limit else ""))
    passing_on = backend == "local" and threading.current_thread() is threading.main_thread()
    before = {signum: signal.signal(signum, _pass_signal_on)
              for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)} \
        if passing_on else {}
    try:
        with GpuSampler(out) as gpu:
            if backend == "local":
                outcomes += run_local(todo, out, workers, Path(entry), report, limit)
            elif backend == "ray":
                outcomes += run_ray(todo, out, workers, Path(entry), ray_address, report, limit)
            else:
                raise UsageError(f"--backend: expected local or ray, got {backend!r}")
    finally:
        for signum, handler in before.items():
            signal.signal(signum, handler)
    info = {**(info or {}), **gpu.summary(), "backend": backend, "workers": workers}
    manifest = _manifest(out, argv, info, outcomes, started)
    write_json_atomic(out / "manifest.json", manifest)
    stamp = started.replace(":", "").replace("-", "")
    (out / "_grid").mkdir(exist_ok=True)
    write_json_atomic(out / "_grid" / f"manifest-{stamp}.json", manifest)
    failed = [o for o in outcomes if o.status == "failed"]
    deferred = sum(o.status == "deferred" for o in outcomes)
    report(f"grid done: {sum(o.status == 'finished' for o in outcomes)} finished, "
           f"{sum(o.status == 'skipped' for o in outcomes)} skipped, {len(failed)} failed"
           + (f", {deferred} deferred (would not end within --hours {hours:g}; the same command starts them)"
              if deferred else "")
           + ("".join(f"\n  FAILED {o.job.label()}: {o.error.splitlines()[-1] if o.error else ''}" for o in failed)))
    return outcomes
