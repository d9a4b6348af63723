"""Result files written whole: a reader (or a run cut short) never sees half a file."""

from __future__ import annotations

import os
import re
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


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` to ``<stem>.part<suffix>`` beside ``path`` (the suffix kept, so writers
    that pick a format from it still can), then rename it onto ``path``; the temporary file
    is removed if ``write`` fails. The file gets the permissions a plain ``open(path, "w")``
    would give it: an existing file's own, else ``0o666`` less the umask (some writers,
    safetensors among them, create theirs ``0o600``, which left exported weights unreadable
    to anyone else)."""
    tmp = path.with_name(f"{path.stem}.part{path.suffix}")
    try:
        mode = stat.S_IMODE(path.stat().st_mode) if path.exists() else 0o666 & ~_umask()
        write(tmp)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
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
