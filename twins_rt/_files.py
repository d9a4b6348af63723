"""Result files written whole: a reader (or a run cut short) never sees half a file."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` to ``<stem>.part<suffix>`` beside ``path`` (the suffix kept, so writers
    that pick a format from it still can), then rename it onto ``path``; the temporary file
    is removed if ``write`` fails. The file gets the permissions a plain ``open(path, "w")``
    would give it (``0o666`` less the umask): some writers (safetensors) create theirs
    ``0o600``, which left exported weights unreadable to anyone else."""
    tmp = path.with_name(f"{path.stem}.part{path.suffix}")
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    """``path.write_text(text)``, written whole (:func:`write_atomic`)."""
    write_atomic(path, lambda tmp: tmp.write_text(text))
