"""A probe pass over every command (decision D-48): the inputs that crashed, leaked a traceback
or were silently accepted, each checked here on small inputs.

- An image whose file name is not UTF-8 is read (``cv2.imread`` of such a name crashed the
  process); a header asking for more pixels than OpenCV decodes is one ``DataError`` naming it.
- Sizes, crops, iterations and batch sizes have stated upper bounds (``twins_rt._limits``)
  in the CLI, in deployment profiles and in training configs; ``steps = 0`` is refused.
- ``train --init`` checks an export's checksum and metadata as ``eval`` does, and refuses
  weights holding NaN or Inf.
- A profile's name stays free text; tune's file names take it through ``safe_name``.
- ``tune``'s tolerances and time limits refuse NaN and out-of-range values in the parser.
"""

from __future__ import annotations

import argparse
import os
import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from twins_rt._limits import MAX_BATCH, MAX_ITERS, MAX_SIDE
from twins_rt.errors import CheckpointError, DataError


def _png(path: Path) -> None:
    ok, buf = cv2.imencode(".png", np.full((8, 16, 3), 90, np.uint8))
    assert ok
    with open(path, "wb") as f:
        f.write(buf.tobytes())


def test_an_image_whose_name_is_not_utf8_is_read(tmp_path):
    from twins_rt.data._io import read_rgb

    raw = os.path.join(os.fsencode(tmp_path), b"\xff\xfe.png")
    _png(Path(os.fsdecode(raw)))
    img = read_rgb(Path(os.fsdecode(raw)))
    assert tuple(img.shape) == (3, 8, 16)


def test_an_image_header_over_the_decoder_limit_is_one_error_naming_the_file(tmp_path):
    from twins_rt.data._io import read_rgb

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    path = tmp_path / "huge.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 100000, 100000, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 10)) + chunk(b"IEND", b""))
    with pytest.raises(DataError, match="huge.png"):
        read_rgb(path)


def test_sizes_iterations_and_batches_have_upper_bounds_on_the_command_line():
    from twins_rt.commands._args import min_int, parse_wxh

    assert parse_wxh(f"{MAX_SIDE}x32") == (MAX_SIDE, 32)
    with pytest.raises(ValueError, match=f"at most {MAX_SIDE}"):
        parse_wxh(f"{MAX_SIDE + 1}x32", flag="--size")
    with pytest.raises(argparse.ArgumentTypeError, match=rf"\[2, {MAX_ITERS}\]"):
        min_int(2, MAX_ITERS)(str(10**8))
    assert min_int(1, MAX_BATCH)(str(MAX_BATCH)) == MAX_BATCH


@pytest.mark.parametrize("key,value", [("iters", 10**9), ("batch", 10**5), ("size", [10**6, 10**6])])
def test_a_profile_past_the_limits_is_refused_by_key(key, value):
    from twins_rt.deploy import ProfileError, profile_from_dict

    with pytest.raises(ProfileError, match=f"key '{key}'"):
        profile_from_dict({"name": "p", "device": "cpu", key: value})


@pytest.mark.parametrize("kw,field", [({"steps": 0}, "steps"), ({"crop": (65536, 65536)}, "crop"),
                                      ({"batch_size": MAX_BATCH + 1}, "batch_size")])
def test_a_training_config_past_the_limits_is_refused_by_field(kw, field):
    from twins_rt.errors import ConfigError
    from twins_rt.train.config import TrainConfig

    with pytest.raises(ConfigError, match=f"TrainConfig.{field}"):
        TrainConfig(**kw)


def _export(path: Path, tensors: dict) -> None:
    from safetensors.torch import save_file

    from twins_rt._state import SHA256_META_KEY, state_checksum

    save_file(tensors, str(path), metadata={SHA256_META_KEY: state_checksum(tensors)})


def test_init_checks_an_exports_checksum(tmp_path):
    from twins_rt.train.loop import load_init

    model = torch.nn.Linear(3, 2)
    path = tmp_path / "w.safetensors"
    _export(path, {k: v.detach().clone() for k, v in model.state_dict().items()})
    assert load_init(model, path) == "model"
    data = bytearray(path.read_bytes())
    data[-3] ^= 0x10  # a bit of the last tensor
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_init(model, path)


def test_init_refuses_weights_holding_nan(tmp_path):
    from twins_rt.train.loop import load_init

    model = torch.nn.Linear(3, 2)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    state["weight"][0, 1] = float("nan")
    torch.save(state, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="'weight' holds NaN"):
        load_init(model, tmp_path / "nan.pt")


@pytest.mark.parametrize("name", ["../../escape", "a/b", ".hidden", "/abs/path", "..", "a\\b"])
def test_tune_names_its_files_after_a_safe_form_of_the_profile_name(tmp_path, name):
    """A profile's name is free text (it round-trips through TOML); the tune report's three
    files take it through ``safe_name``: written whole, inside ``--out``, none elsewhere, and
    the tuned profile inside keeps the name as it was."""
    from twins_rt._files import safe_name
    from twins_rt.deploy import load_profile, profile_from_dict
    from twins_rt.deploy.tune import Tolerance, TuneResult, write_tune_report

    base = profile_from_dict({"name": "base", "device": "cpu"})
    tuned = profile_from_dict({"name": name, "device": "cpu"})
    result = TuneResult(base=base, tuned=tuned, reference_ms=2.0, tuned_ms=1.0, tolerance=Tolerance(),
                        reference_p10_ms=1.9, reference_p90_ms=2.1, seconds=3.0)
    out = tmp_path / "deep" / "out"
    paths = write_tune_report(result, out, device="cpu")
    stem = safe_name(name)
    assert stem != name and "/" not in stem and not stem.startswith(".")
    assert [p.name for p in paths] == [f"{stem}.toml", f"tune-{stem}.json", f"tune-{stem}.md"]
    written = sorted(p for p in tmp_path.rglob("*") if p.is_file())
    assert written == sorted(paths) and all(p.parent == out for p in written)
    assert load_profile(paths[0]).name == name


@pytest.mark.parametrize("flag,value", [("--budget", "nan"), ("--geometry-mean-px", "nan"),
                                        ("--segmentation-agreement", "2"), ("--trial-limit", "0")])
def test_tune_refuses_nan_and_out_of_range_tolerances_in_the_parser(flag, value, capsys):
    from twins_rt.cli import main

    assert main(["tune", "cpu-tiny", flag, value]) == 2
    assert f"argument {flag}" in capsys.readouterr().err


def test_an_empty_or_unreadable_training_config_is_one_line_naming_the_flag(tmp_path, capsys):
    from twins_rt.cli import main

    (tmp_path / "empty.toml").write_text("")
    (tmp_path / "dir.toml").mkdir()
    for path, says in ((tmp_path / "empty.toml", "holds no settings"), (tmp_path / "dir.toml", "cannot read it")):
        assert main(["train", "--config", str(path), "--device", "cpu", "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert f"--config {path}" in err and says in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("flag", ["--devices", "--backends", "--ops", "--precisions"])
def test_check_refuses_a_flag_given_empty(flag, capsys):
    from twins_rt.cli import main

    assert main(["check", flag, ""]) == 2
    assert f"{flag}: expected comma-separated names" in capsys.readouterr().err


@pytest.mark.parametrize("field,value", [("corr_levels", 10**6), ("corr_radius", 33), ("num_classes", 10**9),
                                         ("hidden_dim", 10**5)])
def test_model_config_fields_have_upper_bounds(field, value):
    from twins_rt.models.config import TwinsConfig

    with pytest.raises(ValueError, match=rf"{field} must be an int in \["):
        TwinsConfig(**{field: value})


@pytest.mark.parametrize("args,flag", [(["--runs", "1000000000"], "--runs"), (["--throughput", "100000"], "--throughput"),
                                       (["--batch-sizes", "4,5000"], "--batch-sizes")])
def test_profile_run_counts_and_batch_lists_have_upper_bounds(args, flag, capsys):
    from twins_rt.cli import main

    assert main(["profile", "cpu-tiny", *args]) == 2
    assert f"argument {flag}" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["models", "params", "profile", "train"])
@pytest.mark.parametrize("value", ["0", "65537", "1000000000"])
def test_num_classes_is_bounded_on_every_command(command, value, capsys):
    """``--num-classes`` is refused by the parser, naming the flag and the range, on every
    command that takes it (``models`` once accepted 10**9 and built the heads)."""
    from twins_rt.cli import main

    assert main([command, "--num-classes", value]) == 2
    assert "argument --num-classes: expected an integer in [1, 65536]" in capsys.readouterr().err


@pytest.mark.parametrize("opt,match", [
    ("num_samples=abc", r"DataConfig.options.num_samples \(--data-opt\): expected int for 'synthetic', got 'abc'"),
    ("max_disparity=nan", r"DataConfig.options.max_disparity \(--data-opt\): expected float"),
    ("size=5", r"DataConfig.options.size: expected \[H, W\], two positive integers, got 5"),
    ("num_samples=-3", r"DataConfig.options.num_samples: expected >= 1, got -3 \(--data-opt\)"),
])
def test_data_opt_values_are_checked_and_name_the_flag(opt, match, tmp_path, capsys):
    """A ``--data-opt`` value of the wrong type or range is one line naming the key and the
    flag (these were tracebacks: ``'<' not supported between 'str' and 'int'``), and no run
    folder is left behind."""
    from twins_rt.cli import main

    out = tmp_path / "run"
    assert main(["train", "--data-opt", opt, "--steps", "1", "--device", "cpu", "--out", str(out)]) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not out.exists()


def test_model_opt_type_errors_name_the_flag(tmp_path, capsys):
    from twins_rt.cli import main

    assert main(["train", "--model-opt", "hidden_dim=abc", "--steps", "1", "--device", "cpu",
                 "--out", str(tmp_path / "run")]) == 2
    assert "TrainConfig.model.options.hidden_dim (--model-opt): expected int, got 'abc'" in capsys.readouterr().err
