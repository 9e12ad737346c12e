"""One writer per output file: an exclusive ``flock`` on a hidden lock file beside it.

HDF5's own file locking cannot serve: a SWMR writer drops its lock so that readers can
open the file. ``flock`` locks vanish with the process that holds them (also after
SIGKILL), so a lock file left behind by a killed run never blocks anyone. The `filelock`
package would do the locking too, but it leaves its lock files behind; this removes
them and re-checks the inode after locking, so that a lock taken on a file that its
previous holder just unlinked is not mistaken for the current one.
"""

from __future__ import annotations

import fcntl
import os
import threading
import time
from pathlib import Path

from .errors import OutputError


_HELD: dict[str, int] = {}  # lock files this process holds: the holding thread


def lock_path(target: Path) -> Path:
    """The lock file of ``target``: beside the file a symlink points to, so that every
    name of one file shares one lock (hard links are not followed)."""
    target = real_path(target)
    return target.with_name(f".{target.name}.lock")


def real_path(path) -> Path:
    """``path`` as spelled if no symlink is on its way, else the path it points to (also
    for a file that does not exist yet)."""
    real = Path(os.path.realpath(path))
    return Path(path) if real == Path(os.path.abspath(path)) else real


class WriterLock:
    """``with WriterLock(path):`` holds the lock of ``path`` or raises ``OutputError``; a
    lock this process already holds is entered again without waiting (and kept)."""

    def __init__(self, target):
        self.target = Path(target)
        self.path = lock_path(self.target)
        self.fd: int | None = None

    def acquire(self) -> "WriterLock":
        # this thread holds it already (after_run around its estimates): reentrant
        self.nested = _HELD.get(str(self.path)) == threading.get_ident()
        if self.nested:
            return self
        for _ in range(100):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise OutputError(f"cannot write next to '{self.target}': {err.strerror}") from None
            if not _flock_retrying(fd):
                pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise OutputError(
                    f"'{self.target}' is being written by another stzfield process (pid {pid}); "
                    "wait for it to finish or choose another output file") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.pwrite(fd, str(os.getpid()).encode(), 0)
                self.fd = fd
                _HELD[str(self.path)] = threading.get_ident()
                return self
            os.close(fd)  # locked a file its last holder had just removed: try again
        raise OutputError(f"could not lock '{self.target}'")

    def release(self):
        if getattr(self, "nested", False):
            return
        if self.fd is not None:
            _HELD.pop(str(self.path), None)
            try:
                os.unlink(self.path)
            except OSError:
                pass
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def _flock_retrying(fd, tries=20) -> bool:
    """Exclusive lock, retried for 0.2 s (an ``is_locked`` probe holds it for an instant)."""
    for i in range(tries):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            time.sleep(0.01)
    return False


def is_locked(target) -> bool:
    """Whether another live process holds the writer lock of ``target`` (a lock this
    process holds does not count: whoever wrote the file before it is gone)."""
    path = lock_path(Path(target))
    if str(path) in _HELD:
        return False
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False
