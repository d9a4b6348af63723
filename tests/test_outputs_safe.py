"""Output names from input data never leave --out, every output file is written whole, a failed
pair leaves nothing, NaN predictions are written and drawn, --outputs chooses the kinds."""

from __future__ import annotations

import errno
import json
import logging

import numpy as np
import pytest

from _tiny_run import textured_pair, train_tiny, write_image
from twins_rt._files import SAFE_NAME_BYTES, inside, safe_name
from twins_rt.cli import main


HOSTILE = ["..", ".", "", "/etc/x", "a/b", "a\\b", "x\x00y", "é" * 200, "..." , " lead", ".hidden", "c:d", "infer.json"]


@pytest.mark.parametrize("name", HOSTILE)
def test_safe_name_is_one_component_inside_the_folder(name, tmp_path):
    got = safe_name(name, reserved=frozenset({"infer.json"}))
    assert got not in ("", ".", "..") and "/" not in got and "\\" not in got and "\x00" not in got
    assert not got.startswith(".") and len(got.encode()) <= SAFE_NAME_BYTES and got != "infer.json"
    assert inside(tmp_path, tmp_path / got).parent == tmp_path
    assert (tmp_path / got).resolve().parent == tmp_path.resolve()


def test_safe_name_keeps_good_names_and_tells_hostile_ones_apart():
    for good in ("im0", "frame_0001", "Straße", "左"):
        assert safe_name(good) == good
    assert safe_name("a/b") != safe_name("a\\b")  # both read a_b, the hash differs
    assert len({safe_name(n) for n in HOSTILE}) == len(HOSTILE)


def test_inside_refuses_a_path_outside(tmp_path):
    with pytest.raises(ValueError, match="outside the output folder"):
        inside(tmp_path / "out", tmp_path / "out" / ".." / "x")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "link").symlink_to(tmp_path)
    with pytest.raises(ValueError, match="outside"):
        inside(tmp_path / "out", tmp_path / "out" / "link" / "x")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("run") / "stereo")


def _files_under(root):
    return sorted(p for p in root.rglob("*") if p.is_file())


def test_image_named_dots_writes_inside_out(ckpt, tmp_path):
    """``...png`` has the stem ``..``: its folder used to be ``out/..``, outside --out."""
    left, right = textured_pair(40, 64, 2)
    src, dst = tmp_path / "left", tmp_path / "right"
    for d in (src, dst):
        d.mkdir()
    for stem in ("...", "a"):  # two pairs, so each gets a folder named after its stem
        write_image(src / f"{stem}.png", left)
        write_image(dst / f"{stem}.png", right)
    out = tmp_path / "outer" / "inner"
    assert main(["infer", "--weights", str(ckpt), "--left", str(src), "--right", str(dst), "--out", str(out),
                 "--device", "cpu", "--no-progress"]) == 0
    assert _files_under(tmp_path / "outer") == _files_under(out)  # nothing beside inner/
    names = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert "a" in names and len(names) == 2 and all(n not in (".", "..") for n in names)
    info = json.loads((out / "infer.json").read_text())
    assert {p["name"] for p in info["pairs"]} == set(names)


def test_default_outputs_are_pfm_and_png_and_all_writes_every_kind(ckpt, tmp_path, capsys):
    left, right = textured_pair(40, 64, 2)
    a, b = write_image(tmp_path / "l.png", left), write_image(tmp_path / "r.png", right)
    out = tmp_path / "o"
    assert main(["infer", "--weights", str(ckpt), "-l", str(a), "-r", str(b), "--out", str(out), "--device", "cpu",
                 "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["disparity.pfm", "disparity.png", "infer.json"]
    text = capsys.readouterr().out
    assert "found 1 pair(s)" in text and "pair 1/1" in text and " s" in text and "total:" in text
    out_all = tmp_path / "all"
    assert main(["infer", "--weights", str(ckpt), "-l", str(a), "-r", str(b), "--out", str(out_all),
                 "--device", "cpu", "--no-progress", "--outputs", "all"]) == 0
    assert len(list(out_all.iterdir())) == 10  # 9 files of a semantic stereo pair + infer.json
    assert main(["infer", "--weights", str(ckpt), "-l", str(a), "-r", str(b), "--out", str(tmp_path / "x"),
                 "--device", "cpu", "--no-progress", "--outputs", "pfm,bogus"]) == 2
    assert "bogus" in capsys.readouterr().err


def test_full_disk_leaves_no_partial_file_and_names_it(ckpt, tmp_path, monkeypatch, capsys):
    import twins_rt._files as files

    left, right = textured_pair(40, 64, 2)
    a, b = write_image(tmp_path / "l.png", left), write_image(tmp_path / "r.png", right)
    real, calls = files._write_bytes, []

    def full(tmp, data):  # the second file of the pair hits a full disk, after writing half of it
        calls.append(tmp)
        if len(calls) == 2:
            with open(tmp, "wb") as f:
                f.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        real(tmp, data)

    monkeypatch.setattr(files, "_write_bytes", full)
    out = tmp_path / "o"
    assert main(["infer", "--weights", str(ckpt), "-l", str(a), "-r", str(b), "--out", str(out), "--device", "cpu",
                 "--no-progress", "--outputs", "all"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left" in err[0] and str(out) in err[0]
    assert not out.exists()  # the first file removed, no temporary file, the folder it made removed
    # a folder that held something before stays, with only what it held
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    calls.clear()
    assert main(["infer", "--weights", str(ckpt), "-l", str(a), "-r", str(b), "--out", str(out), "--device", "cpu",
                 "--no-progress"]) == 2
    assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_nan_weights_write_whole_files_and_draw_nan(ckpt, tmp_path, caplog):
    import torch

    from twins_rt.data.formats import read_pfm

    state = torch.load(ckpt, weights_only=True)
    state["model"] = {k: (torch.full_like(v, float("nan")) if v.is_floating_point() else v)
                      for k, v in state["model"].items()}
    state.pop("checksum", None)  # a checkpoint without one loads unverified
    nan_ckpt = tmp_path / "nan.pt"
    torch.save(state, nan_ckpt)
    left, right = textured_pair(40, 64, 2)
    a, b = write_image(tmp_path / "l.png", left), write_image(tmp_path / "r.png", right)
    out = tmp_path / "o"
    with caplog.at_level(logging.WARNING):
        rc = main(["infer", "--weights", str(nan_ckpt), "-l", str(a), "-r", str(b), "--out", str(out),
                   "--device", "cpu", "--no-progress", "--outputs", "all"])
    assert rc == 0
    assert np.isnan(read_pfm(out / "disparity.pfm")).all()
    assert any("not finite" in r.getMessage() for r in caplog.records)
    assert json.loads((out / "infer.json").read_text())["pairs"][0]["non_finite_pixels"] == 40 * 64
    import cv2

    from twins_rt.imaging import NONFINITE_RGB

    pic = cv2.imread(str(out / "disparity.png"))[..., ::-1]
    assert (pic[:40, :64] == np.array(NONFINITE_RGB, np.uint8)).all()
    assert not [p for p in out.iterdir() if ".part-" in p.name]
