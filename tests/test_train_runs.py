"""A training run as a user drives it: one run per folder, Ctrl-C that keeps the run, resume from
the checkpoint's own config, options checked by name, every ``--device`` checked by the parser."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from _tiny_run import SCALE, train_tiny
from test_train import tiny_config
from twins_rt._files import temp_name, write_atomic
from twins_rt._runlock import LOCK_NAME, RunLock
from twins_rt.cli import main
from twins_rt.errors import ConfigError, OutputExistsError
from twins_rt.train import load_checkpoint
from twins_rt.train.loop import Trainer, train

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- one run per folder
def test_a_second_lock_on_a_folder_is_refused_naming_the_holder(tmp_path):
    with RunLock(tmp_path, what="out"):
        with pytest.raises(OutputExistsError, match=rf"out: {tmp_path} is in use by another run \(pid {os.getpid()}\)"):
            RunLock(tmp_path, what="out")
    assert not (tmp_path / LOCK_NAME).exists()  # released and removed
    RunLock(tmp_path).release()


def test_the_lock_of_a_killed_holder_is_free(tmp_path):
    code = (f"import sys, time; sys.path.insert(0, {str(ROOT)!r}); from twins_rt._runlock import RunLock; "
            f"l = RunLock({str(tmp_path)!r}); print('held', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(OutputExistsError, match=f"pid {proc.pid}"):
            RunLock(tmp_path)
        proc.kill()
        proc.wait(timeout=30)
        RunLock(tmp_path).release()  # the kernel dropped the dead holder's lock (its file is still there)
    finally:
        proc.kill()


def test_a_second_trainer_into_a_held_folder_is_refused(tmp_path):
    first = Trainer(tiny_config(tmp_path, "run", steps=1))
    with pytest.raises(OutputExistsError, match="is in use by another run"):
        Trainer(tiny_config(tmp_path, "run", steps=1, overwrite=True))
    first.run()  # releases it
    assert not (tmp_path / "run" / LOCK_NAME).exists()
    train(tiny_config(tmp_path, "run", steps=1, overwrite=True))


def test_a_plain_second_train_into_a_running_folder_names_the_holder(tmp_path):
    """A folder that holds a run's files AND a live lock: the refusal names the running pid
    (not "already holds a run", whose --overwrite advice would then hit the lock anyway);
    once the holder is gone the files are the reason again."""
    from twins_rt._runlock import holder

    out = tmp_path / "run"
    out.mkdir()
    (out / "log.jsonl").write_text('{"step": 1}\n')
    assert holder(out) is None and holder(tmp_path / "missing") is None
    with RunLock(out, what="out"):
        assert holder(out) == str(os.getpid())
        with pytest.raises(OutputExistsError, match=rf"is in use by another run \(pid {os.getpid()}\)"):
            Trainer(tiny_config(tmp_path, "run", steps=1))
    assert holder(out) is None
    # a log without a checkpoint (a run a full disk stopped early): nothing to resume, say so
    with pytest.raises(OutputExistsError, match=r"saved no checkpoint \(log\.jsonl\), so there is nothing to resume; "
                                                r"pass --overwrite"):
        Trainer(tiny_config(tmp_path, "run", steps=1))


def test_the_train_log_names_itself_on_a_full_disk_and_a_resume_keeps_it_whole(tmp_path, monkeypatch):
    """An append that fails (ENOSPC) names the log; the resume rewrite (dropping records past
    the resumed step) goes through a temporary file, so a failure leaves the old log intact."""
    import errno

    from twins_rt import _files
    from twins_rt.train.logs import JsonlLog

    path = tmp_path / "log.jsonl"
    log = JsonlLog(path)
    for step in (1, 2, 3):
        log.write({"step": step, "loss": 1.0 / step})
    before = path.read_text()

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "open", full)
    with pytest.raises(OSError, match=rf"train log {path}: No space left on device"):
        log.write({"step": 4})
    monkeypatch.undo()
    monkeypatch.setattr(_files.os, "replace", full)
    with pytest.raises(OSError, match=rf"train log {path}: No space left on device"):
        JsonlLog(path, resume_step=2)
    monkeypatch.undo()
    assert path.read_text() == before and [p.name for p in tmp_path.iterdir()] == ["log.jsonl"]
    JsonlLog(path, resume_step=2)
    assert path.read_text().count("\n") == 2


def test_temporary_names_are_unique_per_writer_and_a_failed_write_leaves_nothing(tmp_path):
    target = tmp_path / "a.json"
    assert temp_name(target) != temp_name(target) and temp_name(target).suffix == ".json"

    def fail(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        write_atomic(target, fail)
    assert list(tmp_path.iterdir()) == []
    write_atomic(target, lambda tmp: tmp.write_text("{}"))
    assert target.read_text() == "{}" and [p.name for p in tmp_path.iterdir()] == ["a.json"]


# ----------------------------------------------------------------------------- Ctrl-C and resume
def _train_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "twins_rt", "train", "--out", str(out), "--device", "cpu", *SCALE, *extra]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_keeps_the_run_and_resume_needs_no_architecture_flags(tmp_path, sig):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_train_cmd(out, "--steps", "100000", "--log-interval", "1", "--checkpoint-interval",
                                       "100000"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        deadline = time.monotonic() + 240
        while not ((out / "log.jsonl").is_file() and (out / "log.jsonl").read_text().strip()):
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "no step logged in 240 s"
            time.sleep(0.2)
        proc.send_signal(sig)
        text, _ = proc.communicate(timeout=240)
    finally:
        proc.kill()
    assert proc.returncode == 128 + int(sig), text
    ckpt = out / "checkpoint_last.pt"
    step = load_checkpoint(ckpt)["step"]
    assert step >= 1
    assert f"stopped by {sig.name} at step {step} of 100000" in text and f"--resume {ckpt}" in text
    assert "Traceback" not in text
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert records[-1]["step"] == step  # the log holds the last step
    # resume: only the checkpoint and how far (no --backbone, --crop, --model-opt, ..., no --out)
    res = subprocess.run([sys.executable, "-m", "twins_rt", "train", "--resume", str(ckpt), "--steps", str(step + 1),
                          "--no-progress"], capture_output=True, text=True, env=env, timeout=240)
    assert res.returncode == 0, res.stderr
    state = load_checkpoint(ckpt)
    assert state["step"] == step + 1 and state["config"]["model"]["backbone"] == "atto"
    assert state["config"]["crop"] == [32, 64]


def test_resume_refuses_an_architecture_flag_that_disagrees_naming_both_values(tmp_path, capsys):
    ckpt = train_tiny(tmp_path / "a")
    assert main(["train", "--resume", str(ckpt), "--steps", "2", "--backbone", "femto", "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--backbone:" in err and "'atto'" in err and "'femto'" in err and "--init" in err
    assert main(["train", "--resume", str(ckpt), "--steps", "2", "--model-opt", "hidden_dim=32", "--device", "cpu"]) == 2
    assert "--model-opt hidden_dim:" in capsys.readouterr().err


def test_resume_with_nothing_left_is_one_line_and_makes_no_folder(tmp_path, capsys):
    ckpt = train_tiny(tmp_path / "a")
    new = tmp_path / "new" / "deeper"
    assert main(["train", "--resume", str(ckpt), "--out", str(new), "--steps", "1", "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "nothing left to train" in err and "--steps" in err
    assert not (tmp_path / "new").exists()


# ----------------------------------------------------------------------------- options by name
def test_unknown_or_impossible_loss_options_are_one_line_naming_the_valid_keys(tmp_path, capsys):
    assert main(["train", "--steps", "1", "--out", str(tmp_path / "x"), "--device", "cpu", *SCALE,
                 "--loss-opt", "bogus=1"]) == 2
    err = capsys.readouterr().err
    assert "loss_options: unknown key(s) ['bogus']" in err and "num_points" in err
    with pytest.raises(ConfigError, match=r"loss_options.num_points: expected a finite integer >= 1, got 0"):
        tiny_config(tmp_path, "y", loss_options={"num_points": 0})
    assert not (tmp_path / "x").exists()


def test_a_step_with_a_non_finite_loss_and_finite_gradients_is_skipped(tmp_path):
    t = Trainer(tiny_config(tmp_path, "nan", steps=1))
    real = t.objective

    def nan_loss(*args, **kwargs):
        terms = real(*args, **kwargs)
        terms["loss"] = terms["loss"] * 0.0 + terms["loss"].detach() * float("nan")  # NaN value, zero gradient
        return terms

    t.objective = nan_loss
    before = [p.detach().clone() for p in t.model.parameters()]
    batch = next(iter(t.loader()))
    rec = t.train_step(batch)
    assert rec["skipped"] is True
    assert all(torch.equal(a, b.detach()) for a, b in zip(before, t.model.parameters()))
    t.close()


# ----------------------------------------------------------------------------- --device
@pytest.mark.parametrize("command", [["train"], ["eval"], ["infer", "--target", "a.png", "--source", "b.png"],
                                     ["profile", "p.toml"], ["tune", "p.toml"], ["demo"]])
@pytest.mark.parametrize("device", ["gpu0", "meta", "cuda:x"])
def test_every_device_flag_is_checked_by_the_parser(command, device, capsys):
    assert main([*command, "--device", device]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--device" in err and f"expected cpu, cuda or cuda:N, got {device!r}" in err


def test_a_keyboard_interrupt_outside_train_is_one_line(monkeypatch, capsys):
    import twins_rt.commands.info as info

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "run", interrupted)
    assert main(["info"]) == 130
    assert capsys.readouterr().err.strip() == "twins-rt info: interrupted"


# ----------------------------------------------------------------------------- input files
def test_a_config_that_is_not_utf8_is_one_line_naming_the_file(tmp_path, capsys):
    from twins_rt.train import TrainConfig

    bad = tmp_path / "latin1.toml"
    bad.write_bytes('lr = 1e-4 # caf\xe9\n'.encode("latin-1"))
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert f"--config {bad}: not UTF-8 text (byte 0xe9" in err
    with pytest.raises(ConfigError, match=f"{bad}: not UTF-8 text"):
        TrainConfig.from_toml(bad)


def test_images_are_read_as_stored_whatever_their_exif_orientation(tmp_path, caplog):
    import numpy as np
    from PIL import Image

    from twins_rt.data._io import read_rgb

    pixels = np.random.default_rng(0).integers(0, 255, (32, 64, 3), dtype=np.uint8)
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    Image.fromarray(pixels).save(tmp_path / "rot.jpg", exif=exif.tobytes())
    Image.fromarray(pixels).save(tmp_path / "plain.jpg")
    with caplog.at_level("WARNING"):
        img = read_rgb(tmp_path / "rot.jpg")
    assert img.shape == (3, 32, 64)  # OpenCV's default would rotate it to 64 x 32
    assert "EXIF orientation 6" in caplog.text and "rot.jpg" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert read_rgb(tmp_path / "plain.jpg").shape == (3, 32, 64)
    assert "EXIF" not in caplog.text


def test_a_glob_through_a_symlink_loop_gives_each_image_once(tmp_path):
    from twins_rt.data.benchmarks import expand_images

    (tmp_path / "loop").mkdir()
    (tmp_path / "loop" / "a.png").write_bytes(b"x")
    (tmp_path / "loop" / "b.png").write_bytes(b"x")
    (tmp_path / "loop" / "back").symlink_to(tmp_path / "loop", target_is_directory=True)
    (tmp_path / "loop" / "b-again.png").symlink_to(tmp_path / "loop" / "b.png")
    files = expand_images(str(tmp_path / "loop" / "**" / "*.png"), "target")
    assert [f.name for f in files] == ["a.png", "b-again.png"]  # b-again.png sorts before b.png, the file it links to
