"""Result files written whole: a reader (or a run cut short) never sees half a file."""

from __future__ import annotations

import os
import re
import secrets
import stat
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    """This process's umask, read without changing it (``/proc/self/status``, Linux >= 4.7);
    elsewhere by setting and restoring it (process-wide for that instant)."""
    status = Path("/proc/self/status")
    found = re.search(r"^Umask:\s*([0-7]+)$", status.read_text(), re.M) if status.is_file() else None
    if found:
        return int(found.group(1), 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def temp_name(path: Path) -> Path:
    """A temporary name beside ``path``, unique to this writer: ``<stem>.part-<pid>-<random><suffix>``
    (the suffix kept, so writers that pick a format from it still can). Decision: two processes
    writing the same file at once each write their own temporary file, so neither renames the
    other's half-written one into place."""
    return path.with_name(f"{path.stem}.part-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")


def fsync_path(path: Path) -> None:
    """Flush a file (or a folder's entries) to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` to a temporary file beside ``path`` (:func:`temp_name`), fsynced, then
    renamed onto ``path`` (and the folder fsynced); the temporary file is removed if anything
    fails, so a reader never sees half a file and a failed write leaves none. The file gets the
    permissions a plain ``open(path, "w")`` would give it: an existing file's own, else
    ``0o666`` less the umask (some writers, safetensors among them, create theirs ``0o600``,
    which left exported weights unreadable to anyone else)."""
    path = Path(path)
    tmp = temp_name(path)
    try:
        mode = stat.S_IMODE(path.stat().st_mode) if path.exists() else 0o666 & ~_umask()
        write(tmp)
        os.chmod(tmp, mode)
        fsync_path(tmp)
        os.replace(tmp, path)
        fsync_path(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    """``path.write_text(text)``, written whole (:func:`write_atomic`)."""
    write_atomic(path, lambda tmp: tmp.write_text(text))


def make_dirs(path: Path) -> list[Path]:
    """``path.mkdir(parents=True, exist_ok=True)``, returning the folders it created, deepest
    first (``[]`` when ``path`` existed), for :func:`remove_empty_dirs` to undo on failure."""
    path = Path(path)
    missing = []
    p = path
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    path.mkdir(parents=True, exist_ok=True)
    return missing


def remove_empty_dirs(created: list[Path]) -> None:
    """Remove the folders :func:`make_dirs` created (deepest first) that are still empty; stop
    at the first one that holds anything, so nothing written is removed."""
    for p in created:
        if any(p.iterdir()):
            return
        p.rmdir()
