"""The flags a stereo user reaches for: ``--left/-l`` and ``--right/-r``, several paths per flag (a glob
the shell expanded), ``--weights`` in every command, and messages that say what was meant."""

from __future__ import annotations

import json

import pytest

from _tiny_run import textured_pair, train_tiny, write_image
from twins_rt.cli import main
from twins_rt.data.benchmarks import pair_paths
from twins_rt.errors import DataError


@pytest.fixture(scope="module")
def stereo(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("runs") / "stereo")


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    d = tmp_path_factory.mktemp("pairs")
    out = []
    for i in range(2):
        left, right = textured_pair(40, 64, 3, seed=i)
        out.append((write_image(d / "left" / f"{i}.png", left), write_image(d / "right" / f"{i}.png", right)))
    return out


def test_left_and_right_with_several_paths_each(stereo, pairs, tmp_path, capsys):
    out = tmp_path / "o"
    lefts, rights = [str(p[0]) for p in pairs], [str(p[1]) for p in pairs]
    assert main(["infer", "--weights", str(stereo), "-l", *lefts, "-r", *rights, "--out", str(out),
                 "--device", "cpu", "--no-progress"]) == 0
    assert "found 2 pair(s)" in capsys.readouterr().out
    info = json.loads((out / "infer.json").read_text())
    assert [p["target"] for p in info["pairs"]] == lefts and [p["source"] for p in info["pairs"]] == rights
    out2 = tmp_path / "o2"
    assert main(["infer", "--weights", str(stereo), "--left", lefts[0], "--right", rights[0], "--out", str(out2),
                 "--device", "cpu", "--no-progress"]) == 0
    assert (out2 / "disparity.pfm").is_file()


def test_the_help_says_which_image_is_the_reference(capsys):
    assert main(["infer", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--left" in text and "-l" in text and "--right" in text and "-r" in text
    assert "reference image(s): left (stereo; disparity is given for its pixels)" in text


def test_a_stereo_pair_without_its_right_image_says_so(pairs):
    with pytest.raises(DataError, match="for stereo, give the right image"):
        pair_paths([str(pairs[0][0])], None, task="flow")


def test_out_that_is_a_file_is_one_line(stereo, pairs, tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["infer", "--weights", str(stereo), "-l", str(pairs[0][0]), "-r", str(pairs[0][1]),
                 "--out", str(tmp_path / "f"), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert f"--out {tmp_path / 'f'}: exists and is not a folder" in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "f").read_text() == "x"


def test_weights_is_the_flag_of_eval_and_export_too(stereo, tmp_path, capsys):
    assert main(["export", "--weights", str(stereo), "--out", str(tmp_path / "a.safetensors")]) == 0
    assert main(["export", str(stereo), "--out", str(tmp_path / "b.safetensors")]) == 0  # the old spelling
    from safetensors.torch import load_file

    a, b = load_file(tmp_path / "a.safetensors"), load_file(tmp_path / "b.safetensors")
    assert a.keys() == b.keys() and all(a[k].equal(b[k]) for k in a)
    assert main(["export", "--out", str(tmp_path / "c.safetensors")]) == 2
    assert "CHECKPOINT: expected the checkpoint" in capsys.readouterr().err
    for flag in ("--weights", "--checkpoint"):
        assert main(["eval", flag, str(stereo), "--device", "cpu", "--max-samples", "1", "--pictures", "0",
                     "--no-progress", "--data-opt", "num_samples=1", "--data-opt", "size=[32,64]"]) == 0
