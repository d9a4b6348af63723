"""Tripwire (decision D-43): every expected failure of the ``twins-rt`` commands is one stderr
line ``twins-rt <command>: error: ...`` naming the file or field, with exit status 2.

Each case drives the CLI in-process (``twins_rt.cli.main``) with one bad input; the cases
are the kinds of the issue: values that cannot work, wrong types and unknown keys in flags
and TOML, missing / undecodable / truncated files, corrupt checkpoints, weights of another
model, CUDA asked for where there is none, an output folder that holds a run, cannot be
created, is not writable or is full. Model-building cases use the atto backbone and the
scale flags of ``tests/test_readme_commands.py``.
"""

from __future__ import annotations

import errno
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from test_readme_commands import SCALE
from twins_rt import cli
from twins_rt.deploy.profile import DeployProfile

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """One tiny supervised run (atto, 1 step) and the bad files derived from it."""
    d = tmp_path_factory.mktemp("cli_errors")
    run = d / "run"
    assert cli.main(["train", "--steps", "1", "--out", str(run), *SCALE]) == 0
    ck = run / "checkpoint_last.pt"
    raw = ck.read_bytes()
    f = {"dir": d, "run": run, "ckpt": ck}
    f["truncated_pt"] = d / "truncated.pt"
    f["truncated_pt"].write_bytes(raw[: len(raw) // 2])
    state = torch.load(ck, weights_only=True)
    big = max(state["model"].values(), key=lambda t: t.numel())
    at = raw.find(big.numpy().tobytes()[:64])
    flipped = bytearray(raw)
    flipped[at + 5] ^= 0x01
    f["flipped_pt"] = d / "flipped.pt"
    f["flipped_pt"].write_bytes(bytes(flipped))
    f["bare_pt"] = d / "bare.pt"
    torch.save(state["model"], f["bare_pt"])
    from safetensors.torch import save_file

    st = d / "w.safetensors"
    save_file({k: v.contiguous() for k, v in state["model"].items()}, str(st))
    f["truncated_st"] = d / "truncated.safetensors"
    f["truncated_st"].write_bytes(st.read_bytes()[:1000])
    f["garbage_png"] = d / "garbage.png"
    f["garbage_png"].write_bytes(b"this is not an image")
    img = np.random.default_rng(0).integers(0, 255, (64, 128, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    f["good_png"] = d / "good.png"
    f["good_png"].write_bytes(buf.tobytes())
    f["truncated_png"] = d / "truncated.png"
    f["truncated_png"].write_bytes(buf.tobytes()[:40])
    f["cpu_profile"] = d / "cpu.toml"
    f["cpu_profile"].write_text(DeployProfile(name="cpu", size=(128, 64), iters=2, device="cpu").to_toml())
    f["gpu_profile"] = d / "gpu.toml"
    f["gpu_profile"].write_text(DeployProfile(name="gpu", size=(128, 64), iters=2, device="cuda").to_toml())
    f["iters1_profile"] = d / "iters1.toml"
    f["iters1_profile"].write_text(f["cpu_profile"].read_text().replace("iters = 2", "iters = 1"))
    f["unknown_profile"] = d / "unknown.toml"
    f["unknown_profile"].write_text(f["cpu_profile"].read_text().replace("iters = 2", "iterations = 2"))
    tomls = {
        "model_key": "[model]\nlayers = 3\n",
        "data_key": "[data]\nfolder = 'x'\n",
        "wrong_type": "lr = 'fast'\n",
        "model_not_table": "model = 3\n",
        "invalid": "lr = \n",
        "top_key": "learning_rate = 1e-3\n",
    }
    for name, text in tomls.items():
        f[f"toml_{name}"] = d / f"{name}.toml"
        f[f"toml_{name}"].write_text(text)
    f["a_file"] = d / "a_file"
    f["a_file"].write_text("x")
    return f


def _run(argv: list[str], capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    return rc, [line for line in err.splitlines() if line.strip()]


def _check(rc: int, lines: list[str], command: str, *needles: str) -> None:
    assert rc == 2, (rc, lines)
    assert len(lines) == 1, lines  # exactly one line: no traceback, no usage block
    assert lines[0].startswith(f"twins-rt {command}: error: "), lines[0]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


# -------------------------------------------------------------------- train: values and keys
TRAIN_VALUES = [
    (["--lr", "inf"], "TrainConfig.lr"),
    (["--lr", "nan"], "TrainConfig.lr"),
    (["--lr", "-1"], "TrainConfig.lr"),
    (["--grad-clip", "0"], "TrainConfig.grad_clip"),
    (["--grad-clip", "-1"], "TrainConfig.grad_clip"),
    (["--crop", "64x0"], "argument --crop: expected WIDTHxHEIGHT, positive multiples of 32, such as 640x320, got '64x0'"),
    (["--crop", "64x-32"], "argument --crop: expected WIDTHxHEIGHT, positive multiples of 32"),
    (["--crop", "64x33"], "argument --crop: expected WIDTHxHEIGHT, positive multiples of 32"),
    (["--crop", "64,32"], "argument --crop: expected WIDTHxHEIGHT such as 640x320, got '64,32'"),
    (["--crop", "64x32", "--data-opt", "size=[16,16]"], "TrainConfig.crop"),
    (["--steps", "-1"], "TrainConfig.steps"),
    (["--batch-size", "0"], "argument --batch-size: expected an integer in [1, 1024], got 0"),
    (["--iters", "1"], "argument --iters: expected an integer in [2, 1000], got 1"),
    (["--backend", "cuda_fast"], "argument --backend: expected auto or one of opencl, torch, warp, got 'cuda_fast'"),
    (["--seed", "-1"], "TrainConfig.seed"),
    (["--max-minutes", "0"], "TrainConfig.max_minutes"),
    (["--weight-decay", "inf"], "TrainConfig.weight_decay"),
    (["--alpha", "1"], "TrainConfig.alpha"),
    (["--ema-decay", "2"], "TrainConfig.ema_decay"),
    (["--log-interval", "0"], "TrainConfig.log_interval"),
    (["--keep-every", "0"], "TrainConfig.keep_every"),
    (["--workers", "-1"], "TrainConfig.num_workers"),
    (["--device", "gpu"], "--device: expected cpu, cuda or cuda:N, got 'gpu'"),
    (["--num-classes", "0"], "argument --num-classes: expected an integer in [1, 65536], got 0"),
    (["--model-opt", "pretrained=true"], "TrainConfig.model.options.pretrained"),
    (["--model-opt", "nope=1"], "TrainConfig.model.options: unknown key(s) ['nope']"),
    (["--model-opt", "hidden_dim=big"], "TrainConfig.model.options.hidden_dim"),
    (["--model-opt", "novalue"], "--model-opt: expected KEY=VALUE"),
    (["--loss-opt", "=1"], "--loss-opt: expected a KEY"),
    (["--data-opt", "size=abc"], "DataConfig.options.size: expected [H, W], two positive integers, got 'abc'"),
    (["--data", "imagenet"], "TrainConfig.data.name"),
    (["--lr", "abc"], "--lr: invalid float value: 'abc'"),  # argparse: one line too
    (["--mode", "unsupervised"], "--mode: invalid choice"),
    (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
]


@pytest.mark.parametrize("flags, needle", TRAIN_VALUES, ids=[" ".join(f) for f, _ in TRAIN_VALUES])
def test_train_bad_values(flags, needle, tmp_path, capsys):
    rc, lines = _run(["train", "--out", tmp_path / "out", *flags], capsys)
    _check(rc, lines, "train", needle)
    assert not (tmp_path / "out" / "log.jsonl").exists()


@pytest.mark.parametrize("name, needles", [
    ("model_key", ["model_key.toml", "TrainConfig.model: unknown key(s) ['layers']"]),
    ("data_key", ["data_key.toml", "TrainConfig.data: unknown key(s) ['folder']"]),
    ("wrong_type", ["wrong_type.toml", "TrainConfig.lr", "'fast'"]),
    ("model_not_table", ["model_not_table.toml", "[model] must be a table"]),
    ("invalid", ["invalid.toml", "not valid TOML"]),
    ("top_key", ["top_key.toml", "unknown fields ['learning_rate']"]),
])
def test_train_bad_toml(files, name, needles, tmp_path, capsys):
    rc, lines = _run(["train", "--config", files[f"toml_{name}"], "--out", tmp_path / "o"], capsys)
    _check(rc, lines, "train", *needles)


def test_train_missing_config(tmp_path, capsys):
    rc, lines = _run(["train", "--config", tmp_path / "nope.toml"], capsys)
    _check(rc, lines, "train", "nope.toml")


def test_train_string_where_scenes_are_expected(tmp_path, capsys):
    rc, lines = _run(["train", "--data", "vkitti2", "--root", tmp_path, "--data-opt", "scenes=Scene01",
                      "--out", tmp_path / "o"], capsys)
    _check(rc, lines, "train", "DataConfig.options.scenes", "('Scene01',)")


def test_train_unknown_data_opt(tmp_path, capsys):
    rc, lines = _run(["train", "--out", tmp_path / "o", *SCALE, "--data-opt", "colour=1"], capsys)
    _check(rc, lines, "train", "DataConfig.options: unknown key(s) ['colour']")


@NO_CUDA
def test_train_device_cuda_without_cuda(tmp_path, capsys):
    rc, lines = _run(["train", "--device", "cuda", "--out", tmp_path / "o", *SCALE], capsys)
    _check(rc, lines, "train", "TrainConfig.device", "no CUDA device")


def test_flag_errors_name_the_flag_before_any_work(tmp_path, capsys):
    """``--backend`` and ``--iters`` are checked by the parser, so the message names the flag
    (not a profile key or a config field) and nothing is built or written first."""
    for argv, needle in [
        (["profile", "--backbones", "atto", "--iters", "1"], "argument --iters: expected an integer in [2, 1000], got 1"),
        (["profile", "--backbones", "atto", "--backend", "cuda_fast"], "argument --backend: expected auto or one of"),
        (["train", "--backend", "fast", "--out", tmp_path / "o"], "argument --backend: expected auto or one of"),
        (["profile", "--backbones", "atto", "--runs", "0"], "argument --runs: expected an integer in [1, 100000], got 0"),
        (["profile", "--backbones", "atto", "--warmup", "-1"], "argument --warmup: expected an integer in [0, 100000]"),
        (["profile", "--backbones", "atto", "--twin", "fast"], "argument --twin: invalid choice: 'fast'"),
        (["profile", "--backbones", "atto", "--throughput", "0"], "argument --throughput: expected positive"),
        (["tune", "cpu-tiny", "--runs", "0", "--out", tmp_path / "o"], "argument --runs: expected an integer in [1, 100000]"),
        (["tune", "cpu-tiny", "--passes", "0", "--out", tmp_path / "o"], "argument --passes: expected an integer >= 1"),
    ]:
        rc, lines = _run(argv, capsys)
        _check(rc, lines, argv[0], needle)
    assert not (tmp_path / "o").exists()


def test_profile_compile_cache_needs_something_that_compiles(tmp_path, capsys):
    """--compile-cache with nothing compiled (an eager profile, no compiled twin) or on a file is
    one line before any work, not a flag silently ignored."""
    rc, lines = _run(["profile", "cpu-tiny", "--compile-cache", tmp_path / "cc", "--out", tmp_path / "o"], capsys)
    _check(rc, lines, "profile", f"--compile-cache {tmp_path / 'cc'}: nothing here compiles")
    f = tmp_path / "file"
    f.write_text("x")
    rc, lines = _run(["profile", "cpu-tiny", "--twin", "compiled", "--compile-cache", f, "--out", tmp_path / "o"],
                     capsys)
    _check(rc, lines, "profile", f"--compile-cache {f}: exists and is not a folder")
    assert not (tmp_path / "o").exists() and not (tmp_path / "cc").exists()


def test_a_profile_that_is_not_utf8_is_named(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "caf\xe9"\n')
    rc, lines = _run(["profile", bad, "--out", tmp_path / "o"], capsys)
    _check(rc, lines, "profile", f"{bad}: not UTF-8 text (byte 0xe9 at offset 11); TOML files are UTF-8")


def test_backend_auto_overrides_a_saved_backend():
    """``--backend auto`` is a choice, not an absent flag: merged over a checkpoint's or
    config's saved backend it gives ``None`` (each op chooses); no flag keeps the saved one."""
    import argparse

    from twins_rt.commands.train import add_model_arguments, merge, model_overrides

    p = argparse.ArgumentParser()
    add_model_arguments(p)
    saved = {"backend": "warp", "backbone": "atto"}
    assert merge(saved, model_overrides(p.parse_args(["--backend", "auto"])))["backend"] is None
    assert merge(saved, model_overrides(p.parse_args([])))["backend"] == "warp"
    assert merge(saved, model_overrides(p.parse_args(["--backend", "torch"])))["backend"] == "torch"


# -------------------------------------------------------------------- train: files and folders
def test_train_out_holding_a_run(files, capsys):
    log_before = (files["run"] / "log.jsonl").read_text()
    rc, lines = _run(["train", "--steps", "1", "--out", files["run"], *SCALE], capsys)
    _check(rc, lines, "train", str(files["run"]), "--resume", "--overwrite")
    assert (files["run"] / "log.jsonl").read_text() == log_before


def test_train_out_not_a_folder(files, capsys):
    rc, lines = _run(["train", "--out", files["a_file"], *SCALE], capsys)
    _check(rc, lines, "train", "TrainConfig.out_dir", str(files["a_file"]))
    rc, lines = _run(["train", "--out", files["a_file"] / "sub", *SCALE], capsys)
    _check(rc, lines, "train", "TrainConfig.out_dir", "cannot create the folder")


def test_train_out_read_only(tmp_path, monkeypatch, capsys):
    import twins_rt.train.loop as loop

    real = loop.os.access
    monkeypatch.setattr(loop.os, "access", lambda p, mode: False if mode == loop.os.W_OK else real(p, mode))
    rc, lines = _run(["train", "--out", tmp_path / "ro", *SCALE], capsys)  # root ignores chmod: simulated
    _check(rc, lines, "train", "TrainConfig.out_dir", "not writable")


def test_train_out_disk_full(tmp_path, monkeypatch, capsys):
    from twins_rt.train import checkpoint

    def full(f, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint, "_raw_write", full)
    rc, lines = _run(["train", "--steps", "1", "--out", tmp_path / "full", *SCALE], capsys)
    _check(rc, lines, "train", "disk full", str(tmp_path / "full" / "checkpoint_last.pt"))
    assert not list((tmp_path / "full").glob("*.tmp"))


@pytest.mark.parametrize("key, needles", [
    ("truncated_pt", ["truncated.pt", "not a readable torch file"]),
    ("flipped_pt", ["flipped.pt", "checksum mismatch"]),
    ("bare_pt", ["bare.pt", "cannot be resumed"]),
])
def test_train_resume_bad_checkpoint(files, key, needles, tmp_path, capsys):
    rc, lines = _run(["train", "--steps", "2", "--resume", files[key], "--out", tmp_path / "r", *SCALE], capsys)
    _check(rc, lines, "train", *needles)


def test_train_resume_missing_checkpoint(tmp_path, capsys):
    rc, lines = _run(["train", "--resume", tmp_path / "none.pt", "--out", tmp_path / "r", *SCALE], capsys)
    _check(rc, lines, "train", "none.pt")


def test_train_init_from_another_class_count(files, tmp_path, capsys):
    rc, lines = _run(["train", "--init", files["ckpt"], "--num-classes", "5", "--out", tmp_path / "i", *SCALE], capsys)
    _check(rc, lines, "train", f"--init {files['ckpt']}", "weights do not fit the model", "another shape")


# -------------------------------------------------------------------- eval
EVAL_SMALL = ["--max-samples", "1", "--pictures", "0"]


@pytest.mark.parametrize("key, extra, needles", [
    ("truncated_pt", [], ["truncated.pt", "not a readable torch file"]),
    ("flipped_pt", [], ["flipped.pt", "checksum mismatch"]),
    ("ckpt", ["--num-classes", "5"], ["checkpoint_last.pt", "weights do not fit the model"]),
    ("ckpt", ["--teacher"], ["checkpoint_last.pt", "no EMA teacher"]),
    ("ckpt", ["--batch-size", "0"], ["--batch-size"]),
    ("ckpt", ["--alpha", "2"], ["--alpha"]),
    ("ckpt", ["--model-opt", "pretrained=true"], ["model.options.pretrained"]),
    ("ckpt", ["--iters", "1"], ["argument --iters: expected an integer in [2, 1000], got 1"]),
    ("bare_pt", ["--backbone", "femto"], ["bare.pt", "weights do not fit the model"]),
])
def test_eval_bad_inputs(files, key, extra, needles, capsys):
    rc, lines = _run(["eval", "--checkpoint", files[key], *EVAL_SMALL, *extra], capsys)
    _check(rc, lines, "eval", *needles)


@NO_CUDA
def test_eval_device_cuda_without_cuda(files, capsys):
    rc, lines = _run(["eval", "--checkpoint", files["ckpt"], "--device", "cuda", *EVAL_SMALL], capsys)
    _check(rc, lines, "eval", "--device cuda", "no CUDA device")


# -------------------------------------------------------------------- infer
def _infer(files, capsys, *, profile="cpu_profile", target="good_png", source="good_png", extra=()):
    return _run(["infer", "--profile", files[profile], "--target", files[target], "--source", files[source],
                 "--out", files["dir"] / "infer_out", *extra], capsys)


@pytest.mark.parametrize("kw, needles", [
    (dict(target="garbage_png"), ["garbage.png", "could not decode"]),
    (dict(source="truncated_png"), ["truncated.png", "could not decode"]),
    (dict(profile="iters1_profile"), ["iters1.toml", "'iters' must be an integer in [2, 1000], got 1"]),
    (dict(profile="unknown_profile"), ["unknown.toml", "unknown key(s) ['iterations']"]),
    (dict(extra=("--weights", "missing.pt")), ["missing.pt"]),
    (dict(extra=("--weights", "TRUNC_PT")), ["truncated.pt", "not a readable torch file"]),
    (dict(extra=("--weights", "TRUNC_ST")), ["truncated.safetensors", "not a readable safetensors file"]),
    # a `twins-rt train` checkpoint builds its own model now (tests/test_weights_infer.py); a bare state
    # dict has no config and must fit the profile's architecture
    (dict(extra=("--weights", "BARE")), ["bare.pt", "weights do not fit the model", "another shape"]),
])
def test_infer_bad_inputs(files, kw, needles, capsys):
    from twins_rt.train.checkpoint import load_checkpoint

    bare = files["dir"] / "bare.pt"
    torch.save(load_checkpoint(files["ckpt"])["model"], bare)
    subst = {"TRUNC_PT": files["truncated_pt"], "TRUNC_ST": files["truncated_st"], "BARE": bare}
    if "extra" in kw:
        kw = {**kw, "extra": [subst.get(a, a) for a in kw["extra"]]}
    rc, lines = _infer(files, capsys, **kw)
    _check(rc, lines, "infer", *needles)


def test_infer_undecodable_image_leaves_no_folder_and_no_opencv_lines(files, tmp_path, capfd):
    """One line, ours: OpenCV's own ``[ WARN ...]`` / ``[ERROR ...]`` lines (written to the
    process's stderr, not Python's) stay off, and the output folder made for the run is
    removed when its first pair fails, with the parent folders the run made for it."""
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)  # a PNG signature, then no IHDR
    out = tmp_path / "never" / "made" / "out"
    capfd.readouterr()
    rc = cli.main(["infer", "--profile", str(files["cpu_profile"]), "--target", str(bad),
                   "--source", str(files["good_png"]), "--out", str(out)])
    lines = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip() and "Warp CUDA warning" not in ln]
    _check(rc, lines, "infer", "bad.png", "could not decode")
    assert not (tmp_path / "never").exists()


@NO_CUDA
def test_infer_cuda_without_cuda(files, capsys):
    rc, lines = _infer(files, capsys, profile="gpu_profile")
    _check(rc, lines, "infer", "'gpu'", "the profile key device", "no CUDA device")
    rc, lines = _infer(files, capsys, extra=("--device", "cuda"))
    _check(rc, lines, "infer", "--device", "no CUDA device")


@NO_CUDA
def test_profile_and_tune_cuda_without_cuda(files, capsys):
    rc, lines = _run(["profile", files["gpu_profile"], "--runs", "1", "--warmup", "0",
                      "--out", files["dir"] / "prof"], capsys)
    _check(rc, lines, "profile", "no CUDA device")
    rc, lines = _run(["tune", files["gpu_profile"], "--out", files["dir"] / "tune"], capsys)
    _check(rc, lines, "tune", "no CUDA device")


def test_verbose_shows_the_traceback(tmp_path):
    from twins_rt.errors import ConfigError

    with pytest.raises(ConfigError, match="TrainConfig.lr"):
        cli.main(["-v", "train", "--lr", "inf", "--out", str(tmp_path / "o")])


def test_the_cli_parser_imports_neither_torch_nor_the_ops():
    """``twins-rt --help`` and flag errors stay instant: building the whole parser (every
    command module, and ``_args``, which shares ``MIN_ITERS`` with the model through
    ``twins_rt._limits``) must not pull in torch; each command imports it when it runs."""
    code = ("import sys; import twins_rt.cli as c; c.build_parser(); "
            "bad = [m for m in ('torch', 'twins_rt.ops', 'twins_rt.models') if m in sys.modules]; "
            "print(bad); raise SystemExit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
