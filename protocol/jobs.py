"""One run of a grid (``Job``), the parsing of --seeds and --algo that every grid shares, and
resuming: whether a run folder already holds a finished run with the job's configuration.

A run whose ``summary.json`` exists and whose ``config.json`` holds the same values for every flag
the grid passes (algo, env, seed, tag and the pass-through flags) is done; a folder without
``summary.json`` (killed, crashed) is run again and continues from its checkpoint; a run whose
configuration differs, or whose summary.json says it failed (or cannot be read), is run again with
``--fresh`` (protocol/runners.py).
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from hp_hr.variants import VARIANTS
from runkeeper.cli import ALIASES, MAX_SEED, UsageError
from runkeeper.runlog import run_dir
from runkeeper.seeding import PAPER_SEEDS

REPO = Path(__file__).resolve().parents[1]
RUN_PY = REPO / "run.py"


@dataclass(frozen=True)
class Job:
    """One run of the grid: ``run.py --algo algo --env task --seed seed [--tag tag] flags``."""

    algo: str
    task: str
    seed: int
    tag: str = ""
    flags: tuple[str, ...] = ()

    @property
    def method(self) -> str:
        return self.algo + (f"+{self.tag}" if self.tag else "")

    def folder(self, out: str | Path) -> Path:
        return run_dir(out, self.task, self.algo, self.seed, self.tag)

    def command(self, out: str | Path, entry: str | Path = RUN_PY) -> list[str]:
        cmd = [sys.executable, str(entry), "--algo", self.algo, "--env", self.task, "--seed", str(self.seed),
               "--out", str(out)]
        if self.tag:
            cmd += ["--tag", self.tag]
        return cmd + ["--fast-prior"] + list(self.flags) + ["--quiet"]      # the prior's compiled path: same bits

    def label(self) -> str:
        return f"{self.method} {self.task} seed {self.seed}"


def parse_seeds(text: str) -> tuple[int, ...]:
    if text == "paper":
        return tuple(PAPER_SEEDS)
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise UsageError(f"--seeds: expected 'paper' or comma-separated integers, got {text!r}") from None
    if not seeds:
        raise UsageError("--seeds: no seeds given; use 'paper' or e.g. 0,7,13")
    if any(s < 0 or s > MAX_SEED for s in seeds):
        raise UsageError(f"--seeds: every seed must be between 0 and {MAX_SEED}, got {text!r}")
    return seeds


def check_algorithms(algos: Sequence[str]) -> None:
    """Every name in --algo must be an algorithm: a misspelt one is an error, not a silent drop."""
    import difflib
    for a in algos:
        if a not in VARIANTS:
            close = difflib.get_close_matches(a, list(VARIANTS), n=1)
            raise UsageError(f"--algo: unknown algorithm {a!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
                             + f"; choose from {', '.join(VARIANTS)}")


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _dedupe(jobs: Iterable[Job]) -> list[Job]:
    """One job per run folder, first occurrence wins."""
    seen, out = set(), []
    for j in jobs:
        key = (j.task, j.method, j.seed)
        if key not in seen:
            seen.add(key)
            out.append(j)
    return out


def _registry():
    """The task registry lives with the predicates (docs/design.md §1); imported only when a protocol or
    an availability check needs it, so that hp_hr itself depends on nothing of the project."""
    from predicates import registry
    return registry



# --------------------------------------------------------------------------------------------
# Resuming: does a finished run with the same configuration exist?
# --------------------------------------------------------------------------------------------

def flag_values(flags: Sequence[str]) -> dict[str, Any]:
    """``["--total-steps", "100", "--no-early-stop"]`` -> ``{"total_steps": "100", "early_stop": False}``."""
    out: dict[str, Any] = {}
    i = 0
    flags = list(flags)
    while i < len(flags):
        tok = flags[i]
        if not tok.startswith("--"):
            i += 1
            continue
        name, eq, val = tok[2:].partition("=")
        key = name.replace("-", "_")
        key = ALIASES.get(key, key)                  # an old name (SAC's --lr) counts as the new one
        if eq:
            out[key] = val
        elif i + 1 < len(flags) and not flags[i + 1].startswith("--"):
            out[key] = flags[i + 1]
            i += 1
        elif key.startswith("no_"):
            out[key[3:]] = False
        else:
            out[key] = True
        i += 1
    return out


def _same(want: Any, have: Any) -> bool:
    if isinstance(want, bool) or isinstance(have, bool):
        return bool(want) == bool(have) and isinstance(have, bool) == isinstance(want, bool)
    try:
        return math.isclose(float(want), float(have), rel_tol=1e-12, abs_tol=0.0)
    except (TypeError, ValueError):
        return str(want) == str(have)


def _config_diff(job: Job, folder: Path) -> list[str] | None:
    """The job's values that the folder's config.json does not hold ("key=old->new"); None when
    there is no readable config.json."""
    try:
        args = json.loads((folder / "config.json").read_text())["args"]
        args = {ALIASES.get(k, k): v for k, v in args.items()}        # a config from before a rename
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    want = {"algo": job.algo, "env": job.task, "seed": job.seed, "tag": job.tag,
            **{k: v for k, v in flag_values(job.flags).items() if k not in ("quiet", "out", "fresh", "resume", "fast_prior")}}
    return [f"{k}={args.get(k, '?')}->{want[k]}" for k, v in want.items() if k not in args or not _same(v, args[k])]


def done_status(job: Job, out: str | Path) -> tuple[bool, str]:
    """(True, "") if the run's folder holds a summary.json and a config with the job's values.
    An unfinished run whose config differs is "config changed" too: run.py would refuse to continue
    its checkpoint with other settings, so the grid must start it over."""
    folder = job.folder(out)
    if not (folder / "summary.json").exists():
        if not folder.exists():
            return False, "new"
        diff = _config_diff(job, folder)
        return (False, "config changed (unfinished): " + ", ".join(diff)) if diff else (False, "no summary.json")
    try:
        summary = json.loads((folder / "summary.json").read_text())
        status, reason = summary.get("status", "finished"), summary.get("reason", "")
    except (OSError, ValueError, AttributeError):
        return False, "unreadable summary.json"
    if status != "finished":
        return False, f"failed earlier ({reason or status})"
    diff = _config_diff(job, folder)
    if diff is None:
        return False, "unreadable config.json"
    if diff:
        return False, "config changed: " + ", ".join(diff)
    return True, ""
