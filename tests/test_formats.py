"""PFM / .flo / KITTI PNG writers and readers (twins_rt.data.formats), round-trip and byte-level."""

from __future__ import annotations

import numpy as np
import pytest

from twins_rt.data import formats
from twins_rt.errors import DataError


def test_pfm_round_trip_both_endians_and_row_order(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    a[0, 0] = np.inf
    for little in (True, False):
        p = formats.write_pfm(tmp_path / f"d{little}.pfm", a, little_endian=little)
        data = p.read_bytes()
        assert data.startswith(b"Pf\n4 3\n" + (b"-1.0\n" if little else b"1.0\n"))
        body = np.frombuffer(data[len(b"Pf\n4 3\n") + (5 if little else 4):], "<f4" if little else ">f4")
        assert np.array_equal(body[:4], a[-1])  # the file's first row is the image's bottom row
        back = formats.read_pfm(p)
        assert back.dtype == np.float32 and np.array_equal(back, a)


def test_pfm_hand_written_big_endian_colour(tmp_path):
    img = np.random.default_rng(0).random((2, 3, 3)).astype(np.float32)
    p = tmp_path / "c.pfm"
    p.write_bytes(b"PF\n3 2\n1.0\n" + np.flipud(img).astype(">f4").tobytes())
    assert np.array_equal(formats.read_pfm(p), img)


def test_pfm_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.pfm"
    p.write_bytes(b"P5\n3 2\n255\n")
    with pytest.raises(DataError, match="bad.pfm"):
        formats.read_pfm(p)
    p.write_bytes(b"Pf\n3 2\n-1.0\n" + b"\0" * 8)
    with pytest.raises(DataError, match="truncated"):
        formats.read_pfm(p)


def test_flo_round_trip_and_layout(tmp_path):
    f = np.random.default_rng(1).normal(size=(2, 5, 7)).astype(np.float32)
    p = formats.write_flo(tmp_path / "f.flo", f)
    data = p.read_bytes()
    assert data[:4] == b"PIEH" and tuple(np.frombuffer(data[4:12], "<i4")) == (7, 5)
    assert np.frombuffer(data[12:20], "<f4").tolist() == [f[0, 0, 0], f[1, 0, 0]]  # interleaved (u, v)
    assert np.array_equal(formats.read_flo(p), f)
    (tmp_path / "x.flo").write_bytes(b"XXXX" + data[4:])
    with pytest.raises(DataError, match="x.flo.*magic"):
        formats.read_flo(tmp_path / "x.flo")


def test_kitti_pngs_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    d = (rng.random((6, 8)) * 200).astype(np.float32)
    d[0, 0] = np.nan
    dd, dv = formats.read_kitti_disparity(formats.write_kitti_disparity(tmp_path / "d.png", d))
    assert not dv[0, 0] and dv.sum() == 47 and np.abs(dd[dv] - d[dv]).max() <= 1 / 512 + 1e-6
    f = rng.normal(scale=20, size=(2, 6, 8)).astype(np.float32)
    valid = rng.random((6, 8)) > 0.3
    ff, fv = formats.read_kitti_flow(formats.write_kitti_flow(tmp_path / "f.png", f, valid))
    assert np.array_equal(fv, valid) and np.abs(ff[:, fv] - f[:, fv]).max() <= 1 / 128 + 1e-6


def test_read_geometry_by_extension(tmp_path):
    d = np.full((4, 5), 3.5, np.float32)
    d[1, 1] = np.inf
    g, v = formats.read_geometry(formats.write_pfm(tmp_path / "a.pfm", d), "stereo")
    assert g.shape == (1, 4, 5) and not v[1, 1] and v.sum() == 19 and g[0, 1, 1] == 0
    np.save(tmp_path / "b.npy", np.zeros((2, 4, 5), np.float32))
    assert formats.read_geometry(tmp_path / "b.npy", "flow")[0].shape == (2, 4, 5)
    with pytest.raises(DataError, match="expected 1 channel"):
        formats.read_geometry(tmp_path / "b.npy", "stereo")
