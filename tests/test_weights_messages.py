"""Exports carry a SHA-256 of their tensors, verified on load; tampered metadata and files that are no
checkpoint get one line naming the file (and the field)."""

from __future__ import annotations

import json
import logging

import pytest
import torch

from _tiny_run import train_tiny
from twins_rt._state import SHA256_META_KEY, read_state_dict
from twins_rt.cli import main
from twins_rt.errors import CheckpointError
from twins_rt.weights import MODEL_META_KEY, export_weights, load_model_file


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    return export_weights(train_tiny(d / "run"), d / "m.safetensors")


def _rewrite(src, dst, *, meta_edit=None, drop_checksum=False):
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if drop_checksum:
        meta.pop(SHA256_META_KEY)
    if meta_edit:
        meta_edit(meta)
    save_file(tensors, str(dst), metadata=meta)
    return dst


def test_export_stores_a_checksum_and_a_flipped_byte_is_refused(export, tmp_path, capsys):
    from safetensors import safe_open

    with safe_open(str(export), framework="pt") as f:
        assert len(f.metadata()[SHA256_META_KEY]) == 64
    assert read_state_dict(export)  # verifies
    data = bytearray(export.read_bytes())
    data[-3] ^= 0x10  # a byte of the last tensor's data (the header is at the front)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="checksum mismatch") as e:
        load_model_file(bad)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)
    assert main(["export", str(bad), "--out", str(tmp_path / "again.safetensors")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checksum mismatch" in err[0] and str(bad) in err[0]


def test_an_older_export_without_checksum_loads_with_one_warning(export, tmp_path, caplog):
    old = _rewrite(export, tmp_path / "old.safetensors", drop_checksum=True)
    with caplog.at_level(logging.WARNING):
        load_model_file(old)
        load_model_file(old)
    warn = [r.getMessage() for r in caplog.records if "without a checksum" in r.getMessage()]
    assert len(warn) == 1 and str(old) in warn[0]


@pytest.mark.parametrize("field,value", [("num_classes", "abc"), ("hidden_dim", 1.5), ("corr_fp32", "yes"),
                                         ("backbone", "nope"), ("thing_classes", ["a"])])
def test_tampered_metadata_field_is_named(export, tmp_path, field, value):
    def edit(meta):
        d = json.loads(meta[MODEL_META_KEY])
        d["config"][field] = value
        meta[MODEL_META_KEY] = json.dumps(d)

    bad = _rewrite(export, tmp_path / "t.safetensors", meta_edit=edit)
    with pytest.raises(CheckpointError) as e:
        load_model_file(bad)
    msg = str(e.value)
    assert str(bad) in msg and field in msg and "\n" not in msg and "invalid literal" not in msg


def test_tampered_iters_and_weights_fields_are_named(export, tmp_path):
    def edit(meta):
        d = json.loads(meta[MODEL_META_KEY])
        d["iters"] = "12"
        meta[MODEL_META_KEY] = json.dumps(d)

    with pytest.raises(CheckpointError, match="iters"):
        load_model_file(_rewrite(export, tmp_path / "i.safetensors", meta_edit=edit))
    with pytest.raises(CheckpointError, match="metadata dtype"):
        load_model_file(_rewrite(export, tmp_path / "d.safetensors", meta_edit=lambda m: m.update(dtype="int8")))


class _Evil:
    def __reduce__(self):
        return (print, ("ran",))


def test_weights_that_are_no_checkpoint_say_what_they_are(tmp_path):
    evil = tmp_path / "evil.pt"
    torch.save({"model": _Evil()}, evil)
    png = tmp_path / "image.pt"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    for path, kind in ((evil, "Python objects"), (png, "PNG image"), (text, "text file")):
        with pytest.raises(CheckpointError) as e:
            load_model_file(path)
        msg = str(e.value)
        assert str(path) in msg and kind in msg and "expected a `twins-rt train` checkpoint" in msg, msg
        assert "weights_only" not in msg and "\n" not in msg


def test_export_onto_a_full_disk_is_one_line_naming_the_file(export, tmp_path, monkeypatch, capsys):
    import safetensors.torch
    from safetensors import SafetensorError

    def full(*args, **kwargs):
        raise SafetensorError("Error while serializing: IoError(Os { code: 28, kind: StorageFull })")

    monkeypatch.setattr(safetensors.torch, "save_file", full)
    out = tmp_path / "o.safetensors"
    assert main(["export", str(export), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "StorageFull" in err[0]
    assert list(tmp_path.iterdir()) == []  # no partial or temporary file
