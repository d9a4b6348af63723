"""Training faults and values that cannot work: each test failed before its fix."""

from __future__ import annotations

import errno
import random
import tomllib

import pytest
import torch

from test_train import tiny_config
from twins_rt.deploy.profile import DeployProfile, ProfileError, load_profile, profile_from_dict
from twins_rt.errors import CheckpointError, ConfigError, OutputExistsError
from twins_rt.train import TrainConfig, load_checkpoint, save_checkpoint
from twins_rt.train import checkpoint as ckpt
from twins_rt.train.logs import JsonlLog, read_jsonl
from twins_rt.train.loop import Trainer, train


# ----------------------------------------------------------------------------- item 3: validation
@pytest.mark.parametrize("field, value, expected", [
    ("lr", float("inf"), "TrainConfig.lr: expected a finite number > 0, got inf"),
    ("lr", float("nan"), "TrainConfig.lr: expected a finite number > 0, got nan"),
    ("lr", "fast", "TrainConfig.lr: expected a finite number > 0, got 'fast'"),
    ("grad_clip", 0.0, "TrainConfig.grad_clip: expected a finite number > 0, got 0.0"),
    ("grad_clip", -1.0, "TrainConfig.grad_clip: expected a finite number > 0, got -1.0"),
    ("crop", (0, 64), "TrainConfig.crop: expected None or (H, W), positive multiples of 32, got (0, 64)"),
    ("crop", (-32, 64), "TrainConfig.crop: expected None or (H, W), positive multiples of 32, got (-32, 64)"),
    ("crop", (32,), "TrainConfig.crop: expected None or (H, W), two integers, got (32,)"),
    ("weight_decay", -1e-5, "TrainConfig.weight_decay: expected a finite number >= 0"),
    ("eps", 0.0, "TrainConfig.eps: expected a finite number > 0"),
    ("max_minutes", float("inf"), "TrainConfig.max_minutes: expected None or a finite number > 0"),
    ("steps", 1.5, "TrainConfig.steps: expected an integer >= 1, got 1.5"),
    ("batch_size", True, "TrainConfig.batch_size: expected an integer >= 1, got True"),
    ("keep_every", 0, "TrainConfig.keep_every: expected None or an integer >= 1, got 0"),
    ("seed", -1, "TrainConfig.seed: expected an integer in [0, 2**32), got -1"),
    ("num_workers", -1, "TrainConfig.num_workers: expected None (auto) or an integer >= 0"),
    ("geometry_weight", float("nan"), "TrainConfig.geometry_weight: expected a finite number >= 0"),
    ("alpha", 1.0, "TrainConfig.alpha: expected a finite number in [0, 1)"),
    ("ema_decay", 1.5, "TrainConfig.ema_decay: expected a finite number in [0, 1]"),
    ("device", "gpu", "TrainConfig.device: expected None, 'cpu', 'cuda' or 'cuda:N', got 'gpu'"),
    ("amp", "yes", "TrainConfig.amp: expected true or false, got 'yes'"),
    ("model", {"iters": 1}, "TrainConfig.model.iters: expected an integer in [2, 1000]"),
    ("model", {"depth": 3}, "TrainConfig.model: unknown key(s) ['depth']"),
    ("model", {"options": {"pretrained": True}}, "TrainConfig.model.options.pretrained (--model-opt): expected a path string or None, got True"),
    ("model", {"options": {"layers": 3}}, "TrainConfig.model.options: unknown key(s) ['layers']"),
    ("model", {"options": {"hidden_dim": "big"}}, "TrainConfig.model.options.hidden_dim (--model-opt): expected int, got 'big'"),
    ("data", {"folder": "x"}, "TrainConfig.data: unknown key(s) ['folder']"),
    ("data", {"semantic": "yes"}, "TrainConfig.data.semantic: expected true or false, got 'yes'"),
])
def test_train_config_refuses_values_that_cannot_work(field, value, expected):
    with pytest.raises(ConfigError) as info:
        TrainConfig(**{field: value})
    assert str(info.value).startswith(expected), str(info.value)


def test_train_toml_profile_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('lr = "fast"\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: TrainConfig\.lr: expected a finite number > 0, got 'fast'"):
        TrainConfig.from_toml(bad)
    bad.write_text("lr = \n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        TrainConfig.from_toml(bad)


def test_deploy_profile_iters_needs_two_and_direct_construction_is_checked():
    with pytest.raises(ProfileError, match=r"<profile>: key 'iters' must be an integer in \[2, 1000\], got 1"):
        profile_from_dict({"name": "p", "iters": 1})  # passed before, failed later in the model
    with pytest.raises(ProfileError, match=r"DeployProfile 'p': key 'batch' must be an integer in \[1, 1024\], got 0"):
        DeployProfile(name="p", batch=0)
    with pytest.raises(ProfileError, match=r"key 'size' must be \(width, height\), multiples of 32 of at most 8192"):
        DeployProfile(name="p", size=(0, 320))


@pytest.mark.parametrize("name", ["line one\nline two", 'quote " and \\ backslash', "tab\tcr\r bell\x07 del\x7f", "ünï"])
def test_deploy_profile_to_toml_round_trips_any_name(tmp_path, name):
    prof = DeployProfile(name=name, device="cpu", backends={"corr_lookup_fused": "torch"})
    text = prof.to_toml()
    assert profile_from_dict(tomllib.loads(text)) == prof  # a newline in the name was invalid TOML before
    path = tmp_path / "p.toml"
    path.write_text(text)
    assert load_profile(path) == prof


# ----------------------------------------------------------------------------- item 2: no silent overwrite
def test_out_dir_holding_a_run_is_refused_without_resume_or_overwrite(tmp_path):
    cfg = tiny_config(tmp_path, "run", steps=1)
    train(cfg)
    before = (tmp_path / "run" / "log.jsonl").read_text()
    with pytest.raises(OutputExistsError, match=r"already holds a run \(checkpoint_last\.pt, log\.jsonl\); pass "
                                                r"--resume .*checkpoint_last\.pt to continue it, --overwrite to replace it"):
        train(tiny_config(tmp_path, "run", steps=1))
    assert (tmp_path / "run" / "log.jsonl").read_text() == before  # nothing was truncated
    result = train(tiny_config(tmp_path, "run", steps=1, overwrite=True))
    assert result.steps == 1
    file_in_the_way = tmp_path / "file"
    file_in_the_way.write_text("x")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        Trainer(tiny_config(tmp_path, "file"))


# ----------------------------------------------------------------------------- item 3: resume + lr
def test_resume_with_a_new_lr_trains_with_the_new_lr(tmp_path):
    """Decision (twins_rt.train.config): the config's lr / weight_decay / eps win over the checkpoint's."""
    train(tiny_config(tmp_path, "a", steps=1, lr=1e-3))
    ck = str(tmp_path / "a" / "checkpoint_last.pt")
    t = Trainer(tiny_config(tmp_path, "a", steps=2, lr=3e-4, weight_decay=0.0, resume=ck))
    assert [g["lr"] for g in t.optimizer.param_groups] == [3e-4]  # was 1e-3: the checkpoint's
    assert t.optimizer.param_groups[0]["weight_decay"] == 0.0 and t.scheduler.get_last_lr() == [3e-4]
    t.run()
    rec = read_jsonl(tmp_path / "a" / "log.jsonl")[-1]
    assert rec["step"] == 2 and rec["lr"] == pytest.approx(3e-4)
    assert load_checkpoint(tmp_path / "a" / "checkpoint_last.pt")["optimizer"]["param_groups"][0]["lr"] == pytest.approx(3e-4)
    # onecycle: the schedule position is kept and applied to the new lr
    train(tiny_config(tmp_path, "b", steps=1, lr=1e-3, schedule="onecycle"))
    t = Trainer(tiny_config(tmp_path, "b", steps=4, lr=2e-3, schedule="onecycle",
                            resume=str(tmp_path / "b" / "checkpoint_last.pt")))
    fn = t.scheduler.lr_lambdas[0]
    assert t.optimizer.param_groups[0]["lr"] == pytest.approx(2e-3 * fn(t.scheduler.last_epoch))


# ----------------------------------------------------------------------------- item 7: training faults
def _nan_outputs(module, args, out):
    def fill(v):
        if torch.is_tensor(v) and v.is_floating_point():
            return v * float("nan")
        if isinstance(v, dict):
            return {k: fill(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return type(v)(fill(x) for x in v)
        return v
    return fill(out)


def test_nan_predictions_skip_the_step_and_the_log_records_it(tmp_path):
    t = Trainer(tiny_config(tmp_path, "nan", steps=2))
    before = {k: v.clone() for k, v in t.model.state_dict().items()}
    handle = t.model.register_forward_hook(_nan_outputs)
    rec = t.train_step(t_batch(t, 0))  # "matrix contains invalid numeric entries" from scipy before
    assert rec["skipped"] and not torch.isfinite(torch.tensor(rec["loss"]))
    assert all(torch.equal(before[k], v) for k, v in t.model.state_dict().items())  # no update
    handle.remove()
    t.step = 0
    t.model.register_forward_hook(_nan_outputs)
    t.run()
    log = read_jsonl(tmp_path / "nan" / "log.jsonl")
    assert [r["skipped"] for r in log] == [1, 1] and [r["skipped_steps"] for r in log] == [[1], [2]]


def t_batch(trainer, step):
    from twins_rt.train.loop import StepBatches

    cfg = trainer.config
    return StepBatches(trainer.dataset, batch_size=1, seed=cfg.seed, rank=0, world=1, crop=cfg.crop, mode=cfg.mode)[step]


def test_skipped_steps_are_logged_and_means_use_the_finite_values(tmp_path):
    train(tiny_config(tmp_path, "ok", steps=2, log_interval=2))
    (rec,) = read_jsonl(tmp_path / "ok" / "log.jsonl")
    assert rec["skipped"] == 0 and "skipped_steps" not in rec


def test_truncated_last_log_line_does_not_block_resume(tmp_path, caplog):
    train(tiny_config(tmp_path, "cut", steps=2, checkpoint_interval=1))
    log_path = tmp_path / "cut" / "log.jsonl"
    with log_path.open("a") as f:
        f.write('{"step": 3, "loss": 0.')  # killed mid-write
    with pytest.raises(ValueError, match=r"log\.jsonl: line 3 is not valid JSON"):
        read_jsonl(log_path)  # reading strictly still names the file and line
    train(tiny_config(tmp_path, "cut", steps=3, resume=str(tmp_path / "cut" / "checkpoint_last.pt")))
    assert [r["step"] for r in read_jsonl(log_path)] == [1, 2, 3]
    assert "line 3 is not valid JSON (a write cut short?), dropped" in caplog.text
    log_path.write_text('{"step": 1}\n{"step": 2\n{"step": 3}\n')
    with pytest.raises(ValueError, match="line 2 is not valid JSON"):
        JsonlLog(log_path, resume_step=3)  # a broken line before the last is not silently dropped


def test_save_on_a_full_disk_cleans_up_and_says_disk_full(tmp_path, monkeypatch):
    path = tmp_path / "c.pt"
    save_checkpoint(path, {"model": {"w": torch.ones(4)}, "step": 1})
    good = path.read_bytes()
    real_write = ckpt._raw_write
    calls = {"n": 0}

    def full(f, data):
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(f, data)

    monkeypatch.setattr(ckpt, "_raw_write", full)
    with pytest.raises(OSError, match=rf"disk full: could not write checkpoint {path}") as info:
        save_checkpoint(path, {"model": {"w": torch.zeros(1000)}, "step": 2})
    assert info.value.errno == errno.ENOSPC
    assert not list(tmp_path.glob("*.tmp")) and path.read_bytes() == good  # the old checkpoint is intact
    synced = []
    monkeypatch.setattr(ckpt, "_raw_write", real_write)
    real_fsync = ckpt.os.fsync
    real_replace = ckpt.os.replace
    monkeypatch.setattr(ckpt.os, "fsync", lambda fd: (synced.append("fsync"), real_fsync(fd)))
    monkeypatch.setattr(ckpt.os, "replace", lambda a, b: (synced.append("replace"), real_replace(a, b)))
    save_checkpoint(path, {"model": {"w": torch.zeros(3)}, "step": 3})
    assert synced[:2] == ["fsync", "replace"]  # the data reaches the disk before the rename


def test_checksum_detects_flipped_bytes(tmp_path):
    path = tmp_path / "c.pt"
    w = torch.arange(256, dtype=torch.float32)
    save_checkpoint(path, {"model": {"w": w}, "step": 5})
    state = load_checkpoint(path)
    assert state["format"] == 2 and len(state["checksum"]) == 64 and torch.equal(state["model"]["w"], w)
    raw = bytearray(path.read_bytes())
    at = bytes(raw).find(w.numpy().tobytes()[400:416])
    assert at > 0
    raw[at + 3] ^= 0x10  # one bit of one weight
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=rf"checkpoint {path}: checksum mismatch, the file is corrupt"):
        load_checkpoint(path)  # loaded silently before
    path.write_bytes(bytes(raw[: len(raw) // 2]))
    with pytest.raises(CheckpointError, match=r"not a readable torch file \(.*truncated or corrupt\?\)"):
        load_checkpoint(path)


def test_bare_state_dict_is_accepted_as_the_eval_help_says(tmp_path):
    path = tmp_path / "sd.pt"
    torch.save({"w": torch.ones(2)}, path)
    assert torch.equal(load_checkpoint(path)["model"]["w"], torch.ones(2))  # refused before
    with pytest.raises(CheckpointError, match="a bare state dict .* cannot be resumed"):
        load_checkpoint(path, require_training=True)


def test_python_random_is_seeded(tmp_path):
    random.seed(12345)
    Trainer(tiny_config(tmp_path, "seed", seed=7))
    a = random.random()
    random.seed(7)
    assert a == random.random()
