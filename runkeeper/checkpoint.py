"""Checkpoints, resumption and guards: what keeps a long run from being lost or mistaken.

* ``save_checkpoint`` writes ``checkpoint.pt`` atomically (a temporary file in the same folder,
  fsync, rename): the previous checkpoint stays valid until the new one is complete.  The file is
  a one-line header (``HEADER``: the sha256 and length of the payload) followed by the payload,
  ``torch.save``'s bytes; ``load_checkpoint`` checks both before it unpickles anything, so a file
  cut short, zeroed or changed in place is refused (``CheckpointError``), never loaded.  A write
  that fails (``torch.save`` reports a failed write as ``RuntimeError``) raises ``OSError``.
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

import errno
import hashlib
import io
import pickle
import random
import re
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


#: the header line: 128 bytes, the payload's sha256 and its length (space-padded before the newline)
HEADER_BYTES = 128
HEADER = re.compile(rb"HPHR-CHECKPOINT 1 sha256=([0-9a-f]{64}) bytes=([0-9]+) *\n")


class CheckpointError(ValueError):
    """checkpoint.pt is not a checkpoint this code wrote intact; the message says what is wrong."""


class _Hashing:
    """A write-only file that passes bytes on and keeps their sha256 and count."""

    def __init__(self, fh):
        self.fh, self.sha, self.n = fh, hashlib.sha256(), 0

    def write(self, data) -> int:
        self.fh.write(data)
        self.sha.update(data)
        self.n += len(data)
        return len(data)

    def flush(self) -> None:
        self.fh.flush()


class _Payload(io.RawIOBase):
    """The file from its payload on, as a file of its own (positions relative to the payload)."""

    def __init__(self, fh, offset: int):
        super().__init__()
        self.fh, self.offset = fh, offset
        fh.seek(offset)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        return self.fh.readinto(buffer)

    def seek(self, pos: int, whence: int = 0) -> int:
        return self.fh.seek(pos + self.offset if whence == 0 else pos, whence) - self.offset

    def tell(self) -> int:
        return self.fh.tell() - self.offset


def save_checkpoint(run_dir: Path, state: dict) -> Path:
    """``state`` to ``run_dir/checkpoint.pt``, atomically, behind the checksum header.  Any failed
    write raises ``OSError`` (the disk's own error where torch passes it on) and leaves the previous
    checkpoint as it was."""
    def write(fh):
        fh.write(b" " * HEADER_BYTES)
        payload = _Hashing(fh)
        try:
            torch.save(state, payload)
        except RuntimeError as exc:          # torch's report of a failed write (e.g. a full disk)
            cause = exc.__context__ if isinstance(exc.__context__, OSError) else None
            raise OSError(cause.errno if cause is not None else errno.EIO,
                          f"writing the checkpoint failed ({str(exc).splitlines()[0] if str(exc) else 'RuntimeError'})",
                          str(Path(run_dir) / CHECKPOINT_FILE)) from exc
        head = f"HPHR-CHECKPOINT 1 sha256={payload.sha.hexdigest()} bytes={payload.n}".encode()
        fh.seek(0)
        fh.write(head.ljust(HEADER_BYTES - 1) + b"\n")
    return atomic_write(Path(run_dir) / CHECKPOINT_FILE, write)


def verify_checkpoint(path: Path) -> int:
    """Check ``path``'s header and checksum without unpickling; returns the header's length.  Raises
    ``CheckpointError`` naming what is wrong (not a file, empty, zeroed, no header, cut short, changed)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError("not a file")
    with open(path, "rb") as fh:
        head = fh.read(HEADER_BYTES)
        if not head:
            raise CheckpointError("empty")
        match = HEADER.fullmatch(head)
        if match is None:
            if not head.strip(b"\0"):
                raise CheckpointError("its first bytes are zeros")
            if head.startswith(b"PK"):
                raise CheckpointError("no checksum header: written by another version of this code")
            raise CheckpointError("no checkpoint header")
        sha, size, n = hashlib.sha256(), int(match.group(2)), 0
        while chunk := fh.read(2 ** 20):
            sha.update(chunk)
            n += len(chunk)
    if n != size:
        raise CheckpointError(f"{n} payload bytes where the header says {size}: cut short or appended to")
    if sha.hexdigest() != match.group(1).decode():
        raise CheckpointError("the checksum does not match: the file changed after it was written")
    return HEADER_BYTES


def load_checkpoint(run_dir: Path, device: str = "cpu") -> dict | None:
    """The checkpoint in ``run_dir`` (None without one), verified first (``verify_checkpoint``)."""
    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.exists():
        return None
    offset = verify_checkpoint(path)
    with open(path, "rb") as fh:
        return torch.load(_Payload(fh, offset), map_location=device, weights_only=False)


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
