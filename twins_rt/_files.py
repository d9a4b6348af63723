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


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """``data`` written whole to ``path`` (:func:`write_atomic`); every output writer of the
    package (PFM, .flo, KITTI PNG, .npy, PNG pictures, JSON) goes through here, so a full disk
    or a failed encode leaves no partial file. An OSError names ``path`` (decision: the bare
    ``[Errno 28] No space left on device`` said nothing about which file)."""
    path = Path(path)
    try:
        write_atomic(path, lambda tmp: _write_bytes(tmp, data))
    except OSError as exc:
        if str(path) in str(exc):
            raise
        # the temporary file's name (if the error has one) is gone by now: name the file asked for
        raise OSError(exc.errno, f"could not write {path}: {exc.strerror or exc}") from exc
    return path


def _write_bytes(tmp: Path, data: bytes) -> None:
    """The low-level write of :func:`write_bytes_atomic` (tests replace it to simulate a full disk)."""
    with open(tmp, "wb") as f:
        f.write(data)


# ----------------------------------------------------------------------------- names from input data
#: longest name :func:`safe_name` returns, in UTF-8 bytes (NAME_MAX is 255 on Linux and macOS;
#: the margin leaves room for :func:`temp_name`'s ``.part-<pid>-<random>`` and a suffix)
SAFE_NAME_BYTES = 120


def _name_ok(name: str, reserved: frozenset[str]) -> bool:
    if name in ("", ".", "..") or name in reserved or name.startswith(".") or name != name.strip():
        return False
    if len(name.encode("utf-8", "surrogatepass")) > SAFE_NAME_BYTES:
        return False
    return all(ch.isprintable() and ch not in "/\\\x00:" and not 0xD800 <= ord(ch) <= 0xDFFF for ch in name)


def safe_name(name: str, *, reserved: frozenset[str] = frozenset()) -> str:
    """``name`` (taken from input data, e.g. an image's stem) as one safe path component.

    A name that is fine (printable, no separator ``/`` ``\\`` or ``:``, no NUL, not ``.`` / ``..``
    / empty, no leading dot or surrounding blanks, at most :data:`SAFE_NAME_BYTES` UTF-8 bytes,
    not in ``reserved``) is returned as it is, unicode included. Otherwise (decision) every
    offending character becomes ``_``, leading dots and blanks go, the rest is cut to fit, and
    ``-`` plus the first 8 hex digits of the SHA-256 of the original name is appended: the
    result can never leave the folder it is joined to, and two different hostile names still
    get different results (``a/b`` and ``a\\b`` both read ``a_b`` but differ in the hash)."""
    import hashlib

    if _name_ok(name, reserved):
        return name
    digest = hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    clean = "".join(ch if ch.isprintable() and ch not in "/\\\x00:" and not 0xD800 <= ord(ch) <= 0xDFFF else "_"
                    for ch in name).strip().lstrip(".").strip()
    while len(clean.encode("utf-8")) > SAFE_NAME_BYTES - 9:
        clean = clean[:-1]
    return f"{clean}-{digest}" if clean else digest


def inside(folder: Path, path: Path) -> Path:
    """``path``, after checking that it resolves (symlinks followed) to somewhere inside
    ``folder``; a ValueError naming both otherwise. The last check before writing a file whose
    name came from input data."""
    root = Path(folder).resolve()
    real = Path(path).resolve()
    if real != root and root not in real.parents:
        raise ValueError(f"refusing to write {path}: it resolves to {real}, outside the output folder {folder}")
    return Path(path)


def read_toml(path: str | Path, *, label: str, error: type[Exception]) -> dict:
    """A TOML file as a dict; a file that is not UTF-8 or not valid TOML raises ``error`` with
    one line that starts with ``label`` (the file or the flag that named it) and says where."""
    import tomllib

    try:
        f = open(path, "rb")
    except OSError as exc:  # missing, a folder, unreadable: name the flag or file, not only the errno
        raise error(f"{label}: cannot read it: {exc.strerror or exc}") from exc
    with f:
        try:
            return tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise error(f"{label}: not valid TOML: {exc}") from exc
        except UnicodeDecodeError as exc:  # TOML is UTF-8: name the file and the byte
            raise error(f"{label}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start}); "
                        "TOML files are UTF-8") from exc
