"""twins_rt/_files.py: result files written whole (profile reports, op tables, tune trials)."""

from __future__ import annotations

import pytest

from twins_rt._files import make_dirs, remove_empty_dirs, write_atomic, write_text_atomic


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "profile.json"
    write_text_atomic(path, "old")

    def fail(tmp):
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_atomic(path, fail)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["profile.json"]
    seen = []
    write_atomic(tmp_path / "plot.png", lambda tmp: seen.append(tmp.suffix) or tmp.write_bytes(b"png"))
    assert seen == [".png"] and (tmp_path / "plot.png").read_bytes() == b"png"  # the writer sees the suffix


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_written_files_get_a_plain_files_permissions(tmp_path, umask):
    """A writer that creates its file 0o600 (safetensors does) still yields a file with the
    permissions of a plain write: 0o666 less the umask for a new file (as ``twins-rt export``
    writes it), the file's own mode when it is replaced."""
    import os
    import stat

    from twins_rt._files import _umask

    def private(tmp):
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT, 0o600)
        os.close(fd)

    before = os.umask(umask)
    try:
        assert _umask() == umask
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        write_atomic(tmp_path / "w.safetensors", private)
        mode = stat.S_IMODE((tmp_path / "w.safetensors").stat().st_mode)
        assert mode == stat.S_IMODE(plain.stat().st_mode) == 0o666 & ~umask, oct(mode)
        os.chmod(plain, 0o640)
        write_text_atomic(plain, "y")
        assert stat.S_IMODE(plain.stat().st_mode) == 0o640 and plain.read_text() == "y"
    finally:
        os.umask(before)


def test_make_dirs_undone_only_where_empty(tmp_path):
    """``remove_empty_dirs`` removes what ``make_dirs`` made, deepest first, and stops at a
    folder that holds a file (nothing written is lost); an existing folder is never touched."""
    assert make_dirs(tmp_path) == []
    made = make_dirs(tmp_path / "a" / "b" / "c")
    assert made == [tmp_path / "a" / "b" / "c", tmp_path / "a" / "b", tmp_path / "a"]
    (tmp_path / "a" / "keep.txt").write_text("x")
    remove_empty_dirs(made)
    assert not (tmp_path / "a" / "b").exists() and (tmp_path / "a" / "keep.txt").exists()
    made = make_dirs(tmp_path / "x" / "y")
    remove_empty_dirs(made)
    assert not (tmp_path / "x").exists() and tmp_path.exists()
