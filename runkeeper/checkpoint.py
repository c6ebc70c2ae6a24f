"""Checkpoints, resumption and guards: what keeps a long run from being lost or mistaken.

* ``save_checkpoint`` writes ``checkpoint.pt`` atomically (a temporary file in the same folder,
  fsync, rename): the previous checkpoint stays valid until the new one is complete.
* ``rng_state`` / ``set_rng_state`` capture python's, numpy's and torch's global generators.
* ``env_state`` / ``set_env_state`` pickle the sub-envs of a vector env where that restores them
  exactly (classic control, MiniGrid, Sokoban: exact resumption); Box2D worlds and ALE emulators
  pickle without error but do not come back as they were, so ``NOT_RESTORABLE`` refuses them and
  procgen does not pickle at all: those envs are reset on resume instead, as the README states.
* ``SignalFlag`` turns SIGTERM/SIGINT into a flag the training loop polls, so the loop can write a
  checkpoint and stop cleanly.
* ``check_finite`` raises ``NonFiniteError`` naming the quantity and the step.
* ``check_output_dir`` fails at start, not hours later, when ``--out`` is not writable or lacks room.
"""
from __future__ import annotations

import pickle
import random
import shutil
import signal
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from runkeeper.files import atomic_write

CHECKPOINT_FILE = "checkpoint.pt"


class NonFiniteError(RuntimeError):
    """A loss, gradient or parameter became NaN or infinite."""


def save_checkpoint(run_dir: Path, state: dict) -> Path:
    return atomic_write(Path(run_dir) / CHECKPOINT_FILE, lambda fh: torch.save(state, fh))


def load_checkpoint(run_dir: Path, device: str = "cpu") -> dict | None:
    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.exists():
        return None
    return torch.load(path, map_location=device, weights_only=False)


def rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# envs that pickle without error but do not come back as they were: Box2D's world is not in the
# pickle (the restored env fails its first step), and ALE's restored emulator diverges at once
NOT_RESTORABLE = ("gymnasium.envs.box2d", "ale_py")


def env_state(envs) -> bytes | None:
    """The pickled sub-envs and the vector env's bookkeeping, or None where they cannot be pickled
    or would not be restored exactly (``NOT_RESTORABLE``)."""
    if any(type(e.unwrapped).__module__.startswith(NOT_RESTORABLE) for e in envs.envs):
        return None
    try:
        return pickle.dumps({"envs": envs.envs, "autoreset": getattr(envs, "_autoreset_envs", None),
                             "action_space": envs.action_space})
    except Exception:  # noqa: BLE001 -- emulators (ALE) and SWIG objects refuse to pickle
        return None


def set_env_state(envs, blob: bytes | None) -> bool:
    """Restore what ``env_state`` saved; returns False (and changes nothing) when there is nothing."""
    if blob is None:
        return False
    data = pickle.loads(blob)
    envs.envs = data["envs"]
    if data["autoreset"] is not None:
        envs._autoreset_envs = data["autoreset"]
    envs.action_space = data["action_space"]
    return True


class SignalFlag:
    """``flag.requested`` becomes True on SIGTERM or SIGINT; the loop checkpoints and stops."""

    def __init__(self):
        self.requested = False
        self.signum = None
        self._old = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:      # not the main thread (e.g. inside a test runner thread)
                pass

    def _handle(self, signum, frame):
        self.requested = True
        self.signum = signum
        # a second Ctrl-C / SIGTERM ends the process at once, without waiting for the checkpoint
        old = self._old.get(signum)
        signal.signal(signum, old if old is not None else signal.SIG_DFL)

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old if old is not None else signal.SIG_DFL)


def check_finite(name: str, value: Any, step: int) -> None:
    """Raise ``NonFiniteError`` when ``value`` (tensor, array or number) holds a NaN or inf."""
    if isinstance(value, torch.Tensor):
        ok = bool(torch.isfinite(value).all())
    else:
        ok = bool(np.all(np.isfinite(value)))
    if not ok:
        raise NonFiniteError(f"non-finite {name} at step {step}")


def check_parameters(module: torch.nn.Module, step: int, name: str = "parameter") -> None:
    for pname, p in module.named_parameters():
        if not torch.isfinite(p).all():
            raise NonFiniteError(f"non-finite {name} {pname} at step {step}")


def check_output_dir(out: str | Path, needed_bytes: int) -> None:
    """Fail now if ``out`` cannot be written or lacks ``needed_bytes`` of free space."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test."):
            pass
    except OSError as exc:
        raise PermissionError(f"--out: cannot write to {out} ({exc.strerror}); choose a writable folder") from None
    free = shutil.disk_usage(out).free
    if free < needed_bytes:
        raise OSError(f"--out: {out} has {free / 2**20:.0f} MiB free, this run needs about "
                      f"{needed_bytes / 2**20:.0f} MiB (replay and checkpoints); free space or choose another folder")
