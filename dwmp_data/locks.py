"""One writer at a time: an exclusive lock on a dataset or a run directory.

Two ``dwmp collect --resume`` runs on one dataset would both append (duplicating plan items), and
the second one's crash recovery would delete the first one's in-flight files; two pretrains into one
``--out`` would interleave ``metrics.csv``. The lock is ``fcntl.flock`` on a hidden sibling file
(``.NAME.lock`` beside ``NAME``, so the directory itself holds nothing that stock tools would not
expect): the kernel releases it when its holder dies, however it dies, so a stale lock of a dead
process can never block ``--resume``. The file keeps who holds it (pid, command, since when) for the
refusal message; its contents are advisory, the flock is the lock.
"""

from __future__ import annotations

import fcntl
import os
import sys
import tempfile
import time
from pathlib import Path

from dwmp_data.errors import DwmpError


class LockedError(DwmpError, BlockingIOError):
    """Another live process is writing the same dataset or run directory."""


class UnwritableError(DwmpError, PermissionError):
    """An output place that cannot take files: read-only, full, or a file where a directory must be."""


def writable_dir(path: Path | str, what: str) -> Path:
    """``path`` as a directory that takes files (made if missing), or one UnwritableError saying why not."""
    path = Path(path)
    for p in (path, *path.parents):  # a file anywhere on the way is the usual mistake (--root FILE)
        if p.exists() and not p.is_dir():
            raise UnwritableError(f"cannot write {what}: {p} is a file, not a directory")
        if p.exists():
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        raise UnwritableError(f"cannot write {what} in {path} ({e.strerror or e})") from None
    return path


def writable_file(path: Path | str, what: str) -> Path:
    """An output file's place checked before the work that fills it: not a directory, its directory
    writable (:func:`writable_dir`)."""
    path = Path(path)
    if path.is_dir():
        raise UnwritableError(f"{path} is a directory; give a file name for {what}")
    writable_dir(path.parent, what)
    return path


def lock_path(target: Path | str) -> Path:
    target = Path(target).absolute()
    return target.with_name(f".{target.name}.lock")


class DirLock:
    """Exclusive, non-blocking lock on ``target`` (a directory that may not exist yet)."""

    def __init__(self, target: Path | str, what: str = "dataset"):
        self.target, self.what = Path(target), what
        self.path = lock_path(target)
        self._fd: int | None = None

    def acquire(self) -> DirLock:
        if self._fd is not None:
            return self
        # The first thing a writer writes: an unusable output place is refused here, before any work.
        writable_dir(self.path.parent, f"the {self.what} {self.target}")
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise UnwritableError(f"cannot write beside {self.target} ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise LockedError(f"{self.target} is in use by {holder}; wait for it to finish or stop it, then run again") from None
        os.ftruncate(fd, 0)
        cmd = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:300]
        os.pwrite(fd, f"pid {os.getpid()} ({cmd}, since {time.strftime('%Y-%m-%d %H:%M:%S')})\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        os.ftruncate(self._fd, 0)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __del__(self) -> None:
        # An abandoned holder lets go as a dead process would (closing the fd drops the flock).
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> DirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
