"""Files written all at once or not at all (checkpoints, summaries, rewritten CSVs, report files), the
lock that keeps a second process out of a run folder, and the clean-up of temporary files a killed
writer left behind."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

try:
    import fcntl
except ImportError:                      # not POSIX: the lock falls back to the pid check alone
    fcntl = None

# the mode a plainly created file gets (0644 under the usual umask 022); mkstemp alone would give 0600.
# Read once, at import, in the main thread: os.umask can only be read by setting it.
_UMASK = os.umask(0o022)
os.umask(_UMASK)
FILE_MODE = 0o666 & ~_UMASK
TMP_SUFFIX = ".tmp"


def atomic_write(path: Path, write: Callable[[Any], Any]) -> Path:
    """Write a file all at once or not at all: ``write(fh)`` fills a temporary binary file in the
    same folder (named ``.<name>*.tmp``), which is fsynced and renamed into place; on any error the
    target is untouched and the temporary file removed.  The file gets the umask's mode."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=TMP_SUFFIX)
    try:
        if hasattr(os, "fchmod"):
            os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json_atomic(path: Path, obj: Any) -> None:
    """JSON (indented, sorted keys) written with ``atomic_write``."""
    text = json.dumps(obj, indent=2, sort_keys=True, default=str)
    atomic_write(path, lambda fh: fh.write(text.encode()))


def remove_stale_temporaries(folder: Path) -> list[str]:
    """Delete the ``.<name>*.tmp`` files that ``atomic_write`` leaves only when its process was killed
    mid-write (SIGKILL during a checkpoint); call it while holding the folder's ``FolderLock``, so no
    live writer owns them.  Returns the names removed."""
    removed = []
    for p in Path(folder).glob(".*" + TMP_SUFFIX):
        if p.is_file() and p.name != LOCK_FILE:
            p.unlink(missing_ok=True)
            removed.append(p.name)
    return removed


LOCK_FILE = ".lock"


class FolderBusy(RuntimeError):
    """Another live process holds the folder's lock; the message names its pid."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:              # alive, owned by another user
        return True
    return True


class FolderLock:
    """One process per run folder.  ``<folder>/.lock`` names the holder's pid.  On POSIX the lock is
    an ``flock`` on that file, which the kernel drops when the holder dies in any way (SIGKILL
    included), so a lock file left behind by a killed process is simply taken over by the next
    one; elsewhere a lock file whose pid no longer runs is taken over.  ``release`` removes the file."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / LOCK_FILE
        self.fd: int | None = None
        Path(folder).mkdir(parents=True, exist_ok=True)
        for _ in range(10):              # the file may be removed by its holder between open and lock
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, FILE_MODE)
            if not self._lock(fd):
                holder = self._holder(fd)
                os.close(fd)
                raise FolderBusy(f"{folder} is in use by another process (pid {holder}, named in {self.path})")
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.fd = fd
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
                os.write(fd, f"{os.getpid()}\n".encode())
                return
            os.close(fd)
        raise FolderBusy(f"{folder}: could not take {self.path}")

    def _lock(self, fd: int) -> bool:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                return False
        holder = self._holder(fd)        # no flock: the pid the file names decides
        return not (holder.isdigit() and int(holder) != os.getpid() and _pid_alive(int(holder)))

    @staticmethod
    def _holder(fd: int) -> str:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            return os.read(fd, 64).decode(errors="replace").strip() or "unknown"
        except OSError:
            return "unknown"

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.unlink(self.path)         # first unlink, then unlock: a waiter re-checks the inode
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None
