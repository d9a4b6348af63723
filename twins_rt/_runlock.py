"""One writer per run folder: an advisory ``fcntl.flock`` on ``<folder>/.twins-rt.lock``.

Decisions:

- ``flock`` (not a pid file alone): the kernel drops the lock when its holder exits, also
  after ``kill -9``, so a crashed run never leaves a folder locked.
- Non-blocking: a second run into the same folder is refused at once, naming the holder's
  pid (written into the lock file by the holder), instead of waiting behind it.
- The lock file is unlinked on release. A run that opened the file just before it was
  unlinked could lock a file no longer in the folder, so after locking the holder checks that
  the path still names the inode it locked, and otherwise tries again.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from twins_rt.errors import OutputExistsError

LOCK_NAME = ".twins-rt.lock"


def holder(folder: str | Path) -> str | None:
    """The pid (as the holder wrote it, ``"unknown"`` before it has) of the live run holding
    ``folder``'s lock, or ``None`` when no run holds it. Takes no lock: a shared, non-blocking
    probe that is dropped at once, so a refusal can name the running process before any
    other check on the folder's contents."""
    try:
        fd = os.open(Path(folder) / LOCK_NAME, os.O_RDONLY)
    except (FileNotFoundError, NotADirectoryError):
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
    finally:
        os.close(fd)  # closing drops a shared lock taken above
    return None


class RunLock:
    """Hold the run lock of ``folder`` (which must exist) until :meth:`release`.

    Raises :class:`~twins_rt.errors.OutputExistsError` naming ``what`` and the holder's pid
    when another process (or another lock in this one) holds it."""

    def __init__(self, folder: str | Path, *, what: str = "the folder") -> None:
        self.path = Path(folder) / LOCK_NAME
        self._fd: int | None = None
        for _ in range(8):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
                os.close(fd)
                raise OutputExistsError(f"{what}: {Path(folder)} is in use by another run (pid {holder}); "
                                        f"wait for it to end or choose another folder") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                self._fd = fd
                return
            os.close(fd)  # the file was replaced between open and flock: lock the one in the folder
        raise OutputExistsError(f"{what}: could not lock {self.path} (it kept being replaced)")

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Unlink the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()
