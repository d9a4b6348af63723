"""Pseudo-label threshold, EMA, checkpoints, and tiny supervised / semi-supervised runs that resume exactly."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest
import torch

from twins_rt.data import DataConfig
from twins_rt.train import EMATeacher, ModelConfig, TrainConfig, load_checkpoint, pseudo_label_mask, quantile_threshold, save_checkpoint
from twins_rt.train.logs import read_jsonl
from twins_rt.train.pseudo import selected_share

# the smallest model the model code offers: timm's ConvNeXt atto and one-layer decoders
TINY = dict(pixel_decoder_layers=1, decoder_layers=1, decoder_dim=32, num_queries=4, decoder_heads=2, pixel_decoder_ffn=32,
            decoder_ffn=32, hidden_dim=16, uncertainty_k=2, uncertainty_hidden=8, corr_levels=2, corr_radius=2)


def tiny_init(tmp_path, name: str = "init.pt", *, seed: int = 0) -> str:
    """A tiny model's weights (a bare state dict) to start a semi run from (``--init``)."""
    from twins_rt.data.registry import build_dataset
    from twins_rt.train.loop import build_model

    path = tmp_path / name
    if not path.exists():
        cfg = tiny_config(tmp_path, "_init")
        torch.manual_seed(seed)
        torch.save(build_model(cfg.model, build_dataset(cfg.data)).state_dict(), path)
    return str(path)


def tiny_config(tmp_path, name: str, *, mode: str = "supervised", steps: int = 3, **kw) -> TrainConfig:
    args = dict(
        model=ModelConfig(backbone="atto", backend="torch", iters=2, options=TINY),
        data=DataConfig(options={"num_samples": 3, "size": [32, 80], "num_objects": [1, 2]}),
        mode=mode, steps=steps, batch_size=1, crop=(32, 64), out_dir=str(tmp_path / name), log_interval=1,
        checkpoint_interval=10, loss_options={"num_points": 64}, progress=False, ema_decay=0.9,
    )
    return TrainConfig(**{**args, **kw})


# ----------------------------------------------------------------------------- threshold
def test_threshold_by_hand():
    u = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]).view(1, 1, 1, 5)
    # median 3, mean absolute deviation 6 / 5
    assert quantile_threshold(u, 0.5).item() == pytest.approx(3.0)
    assert quantile_threshold(u, 0.75).item() == pytest.approx(3.0 + 1.2 * math.log(0.5))
    assert pseudo_label_mask(u, 0.5).view(-1).tolist() == [True, True, False, False, False]
    assert quantile_threshold(u.repeat(3, 1, 1, 1), 0.1).shape == (3,)
    with pytest.raises(ValueError, match="alpha"):
        quantile_threshold(u, 1.0)
    with pytest.raises(ValueError, match="u"):
        quantile_threshold(u[0], 0.5)


@pytest.mark.parametrize("alpha", [0.0, 0.2, 0.5, 0.8, 0.95])
def test_threshold_share_on_laplace_maps(alpha):
    # For u ~ Laplace(mu, b): F(tau) = 1 - alpha if alpha >= 1/2, else 1 - 1 / (4 (1 - alpha)).
    g = torch.Generator().manual_seed(0)
    mu = torch.tensor([0.5, 2.0, 10.0]).view(3, 1, 1, 1)
    b = torch.tensor([0.1, 1.0, 3.0]).view(3, 1, 1, 1)
    e = torch.empty(3, 1, 200, 200).exponential_(generator=g)
    sign = torch.where(torch.rand(3, 1, 200, 200, generator=g) < 0.5, -1.0, 1.0)
    u = mu + b * sign * e
    share = pseudo_label_mask(u, alpha).float().mean(dim=(1, 2, 3))
    expected = selected_share(alpha)
    assert expected == pytest.approx(1 - alpha if alpha >= 0.5 else 1 - 1 / (4 * (1 - alpha)))
    assert torch.allclose(share, torch.full((3,), expected), atol=0.01), (share, expected)
    valid = torch.zeros_like(u, dtype=torch.bool)
    valid[..., :100, :] = True
    m = pseudo_label_mask(u, alpha, valid)
    assert not m[..., 100:, :].any()
    assert torch.allclose(m[..., :100, :].float().mean(dim=(1, 2, 3)), torch.full((3,), expected), atol=0.015)


# ----------------------------------------------------------------------------- EMA, checkpoint
def test_ema_update():
    s = torch.nn.Linear(2, 2)
    t = EMATeacher(s, decay=0.75)
    w0 = t.module.weight.clone()
    with torch.no_grad():
        s.weight.add_(1.0)
    t.update(s)
    assert torch.allclose(t.module.weight, 0.75 * w0 + 0.25 * s.weight)
    assert not t.module.weight.requires_grad and not t.module.training


def test_checkpoint_atomic_and_safe(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", {"model": {"w": torch.ones(2)}, "step": 3})
    assert path.exists() and not list(tmp_path.glob("*.tmp"))
    assert load_checkpoint(path)["step"] == 3
    torch.save({"model": {}, "evil": os.system}, tmp_path / "bad.pt")
    with pytest.raises(Exception):
        load_checkpoint(tmp_path / "bad.pt")  # weights_only refuses arbitrary objects
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint(tmp_path / "nope.pt")


def test_config_checks(tmp_path):
    with pytest.raises(ValueError, match="TrainConfig.mode"):
        tiny_config(tmp_path, "x", mode="unsup")
    with pytest.raises(ValueError, match="TrainConfig.crop"):
        tiny_config(tmp_path, "x", crop=(30, 64))
    cfg = tiny_config(tmp_path, "x")
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown fields"):
        TrainConfig.from_dict({"stepz": 1})


# ----------------------------------------------------------------------------- tiny runs
def _flat(state: dict) -> dict:
    out = {}
    for k, v in state.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": vv for kk, vv in _flat(v).items()})
        else:
            out[k] = v
    return out


def _same(a, b) -> bool:
    if torch.is_tensor(a):
        return torch.equal(a, b)
    return a == b


@pytest.mark.parametrize("mode", ["supervised", "semi"])
def test_tiny_run_resumes_exactly(tmp_path, mode):
    from twins_rt.train import Trainer, train

    init = tiny_init(tmp_path) if mode == "semi" else None
    full = train(tiny_config(tmp_path, "full", mode=mode, steps=3, keep_every=2, init=init))
    assert full.steps == 3 and full.checkpoint.exists() and full.curve.stat().st_size > 0
    log_full = read_jsonl(full.log)
    assert [r["step"] for r in log_full] == [1, 2, 3] and all(math.isfinite(r["loss"]) for r in log_full)
    if mode == "semi":
        assert all(0.0 <= r["pseudo_share"] <= 1.0 for r in log_full)
    ckpt = load_checkpoint(tmp_path / "full" / "checkpoint_0000002.pt")
    assert ckpt["step"] == 2 and (ckpt["teacher"] is not None) == (mode == "semi")

    if mode == "semi":  # the student's uncertainty head stays as --init gave it (train/config.py)
        init_sd = torch.load(init, weights_only=True)
        assert all(torch.equal(v, init_sd[k]) for k, v in ckpt["model"].items() if k.startswith("uncertainty."))
        assert all("loss_nll" not in r and 0.0 < r["ema_momentum"] < 1.0 for r in log_full)
    resumed = Trainer(tiny_config(tmp_path, "resumed", mode=mode, steps=3, resume=str(tmp_path / "full" / "checkpoint_0000002.pt")))
    state = resumed.state_dict()
    assert state["step"] == 2
    for part in ("model", "optimizer", "scheduler", "scaler", "teacher"):
        if ckpt[part] is None:
            assert state[part] is None
            continue
        a, b = _flat(ckpt[part]), _flat(state[part])
        assert a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a), part
    assert torch.equal(state["rng"][0]["torch"], ckpt["rng"][0]["torch"])
    out = resumed.run()
    log_res = read_jsonl(out.log)
    assert [r["step"] for r in log_res] == [3]
    # each record names the step its process started from (benchmarks/train_throughput.py splits on it)
    assert [r["start_step"] for r in log_full] == [0, 0, 0] and log_res[0]["start_step"] == 2
    assert all(r["pairs_per_s"] > 0 for r in log_full + log_res)
    gaps = [b["time"] - a["time"] for a, b in zip(log_full, log_full[1:])]  # batch 1, one step per record
    assert [r["pairs_per_s"] for r in log_full[1:]] == pytest.approx([1 / g for g in gaps], rel=1e-6)
    for k in ("loss", "loss_geometry", "loss_parsing"):
        assert log_res[0][k] == pytest.approx(log_full[-1][k], rel=1e-5, abs=1e-6), k
    final_a = load_checkpoint(full.checkpoint)["model"]
    final_b = load_checkpoint(out.checkpoint)["model"]
    assert all(torch.allclose(final_a[k].float(), final_b[k].float(), rtol=1e-4, atol=1e-6) for k in final_a)


def test_profiles_load():
    from pathlib import Path

    import twins_rt.train

    folder = Path(twins_rt.train.__file__).parent / "profiles"
    sup = TrainConfig.from_toml(folder / "vkitti2_supervised.toml")
    semi = TrainConfig.from_toml(folder / "cityscapes_semi.toml")
    assert sup.mode == "supervised" and sup.crop == (256, 512) and sup.data.name == "vkitti2" and sup.lr == 1e-4
    assert semi.mode == "semi" and semi.crop == (512, 1024) and semi.model.num_classes == 19


def test_max_minutes_stops_cleanly(tmp_path):
    from twins_rt.train import train

    # a budget of ~0 s: the run stops after its first step, as if steps were reached
    out = train(tiny_config(tmp_path, "budget", steps=50, max_minutes=1e-9))
    assert out.steps == 1 and out.checkpoint.exists() and out.curve.stat().st_size > 0
    assert [r["step"] for r in read_jsonl(out.log)] == [1]
    assert load_checkpoint(out.checkpoint)["step"] == 1
    with pytest.raises(ValueError, match="max_minutes"):
        TrainConfig(max_minutes=0)


# ----------------------------------------------------------------------------- semi start, EMA schedule
def test_semi_without_init_is_refused_naming_init(tmp_path, capsys):
    from twins_rt import cli
    from twins_rt.errors import ConfigError
    from twins_rt.train import Trainer

    with pytest.raises(ConfigError, match="--init"):
        Trainer(tiny_config(tmp_path, "semi", mode="semi"))
    assert not (tmp_path / "semi").exists()  # refused before anything is written
    TrainConfig.from_toml(Path(__file__).resolve().parents[1] / "twins_rt/train/profiles/cityscapes_semi.toml")  # profiles still load
    capsys.readouterr()
    rc = cli.main(["train", "--mode", "semi", "--steps", "1", "--out", str(tmp_path / "cli"), "--no-progress"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2 and len(err) == 1 and err[0].startswith("twins-rt train: error: TrainConfig.init:") and "--init" in err[0]
    with pytest.raises(ValueError, match="TrainConfig.init_from"):
        tiny_config(tmp_path, "x", init_from="ema")


def _perturbed(state: dict, delta: float) -> dict:
    return {k: (v + delta if v.is_floating_point() else v.clone()) for k, v in state.items()}


def test_init_from_teacher_or_student(tmp_path):
    from twins_rt.train import Trainer
    from twins_rt.train.loop import load_init

    base = torch.load(tiny_init(tmp_path), weights_only=True)
    student, teacher = _perturbed(base, 0.25), _perturbed(base, -0.5)
    semi_ckpt = save_checkpoint(tmp_path / "semi.pt", {"model": student, "teacher": teacher, "step": 7})
    sup_ckpt = save_checkpoint(tmp_path / "sup.pt", {"model": student, "teacher": None, "step": 7})

    def same(module, state):
        sd = module.state_dict()
        return all(torch.equal(sd[k], state[k]) for k in state)

    for init, init_from, want in [(semi_ckpt, "teacher", teacher), (semi_ckpt, "student", student),
                                  (sup_ckpt, "teacher", student), (sup_ckpt, "student", student)]:
        tr = Trainer(tiny_config(tmp_path, f"i-{init.stem}-{init_from}", mode="semi", init=str(init), init_from=init_from))
        assert tr.init_weights == ("teacher" if want is teacher else "model")
        assert same(tr.model, want) and same(tr.teacher.module, want)  # student and teacher start alike
    assert TrainConfig().init_from == "teacher"
    model = Trainer(tiny_config(tmp_path, "plain")).model
    assert load_init(model, semi_ckpt) == "teacher" and same(model, teacher)


def test_kitti2015_profile_is_the_papers_last_stage():
    import twins_rt.train

    folder = Path(twins_rt.train.__file__).parent / "profiles"
    k = TrainConfig.from_toml(folder / "kitti2015_semi.toml")
    assert k.mode == "semi" and k.steps == 5000 and k.crop == (256, 512) and k.batch_size == 1
    assert k.data.name == "kitti2015" and k.data.split == "train" and k.data.geometry_labels is False
    assert k.model.num_classes == 19 and (k.lr, k.eps, k.weight_decay) == (1e-4, 1e-8, 1e-5) and k.init_from == "teacher"
    with pytest.raises(ValueError, match="--init"):
        k.check_semi_start()
    from dataclasses import replace

    replace(k, init="runs/cityscapes_semi/checkpoint_last.pt").check_semi_start()


def test_ema_cosine_schedule():
    from twins_rt.train.ema import ema_momentum

    assert ema_momentum(5, 10, base=0.999) == 0.999  # constant
    m = [ema_momentum(i, 100, base=0.992, final=1.0, schedule="cosine") for i in range(101)]
    assert m[0] == pytest.approx(0.992) and m[50] == pytest.approx(0.996) and m[100] == pytest.approx(1.0)
    assert all(a <= b for a, b in zip(m, m[1:]))
    assert m[25] == pytest.approx(1.0 - 0.008 * (1 + math.cos(math.pi / 4)) / 2)
    s = torch.nn.Linear(2, 2)
    t = EMATeacher(s, decay=0.5)
    w0 = t.module.weight.clone()
    with torch.no_grad():
        s.weight.add_(1.0)
    t.update(s, decay=1.0)
    assert torch.equal(t.module.weight, w0)  # momentum 1 freezes the teacher
    with pytest.raises(ValueError, match="ema_schedule"):
        TrainConfig(ema_schedule="linear")
    with pytest.raises(ValueError, match="ema_decay_final"):
        TrainConfig(ema_schedule="cosine", ema_decay=0.99, ema_decay_final=0.9)


def test_semi_run_with_cosine_ema_and_uncertainty_on(tmp_path):
    from twins_rt.train import train
    from twins_rt.train.ema import ema_momentum

    init = tiny_init(tmp_path)
    out = train(tiny_config(tmp_path, "cos", mode="semi", steps=2, init=init, ema_schedule="cosine",
                            ema_decay=0.9, semi_uncertainty=True))
    log = read_jsonl(out.log)
    assert [r["ema_momentum"] for r in log] == pytest.approx([ema_momentum(i, 2, base=0.9, schedule="cosine") for i in (0, 1)])
    assert all(math.isfinite(r["loss_nll"]) for r in log)  # semi_uncertainty=True trains sigma on the pseudo labels
    init_sd = torch.load(init, weights_only=True)
    final = load_checkpoint(out.checkpoint)["model"]
    assert any(not torch.equal(v, init_sd[k]) for k, v in final.items() if k.startswith("uncertainty."))


def test_adjust_gamma_option():
    from twins_rt.train.losses import TwinsLoss, sequence_weights
    from twins_rt.train.objective import Objective

    assert sequence_weights(16, 0.9, adjust_gamma=True) == pytest.approx(sequence_weights(16, 0.9))  # RAFT-Stereo's 16
    assert sequence_weights(12, 0.9, adjust_gamma=True)[0] == pytest.approx(0.9 ** 15)
    gt = torch.zeros(1, 1, 4, 4)
    preds = [torch.full_like(gt, float(i + 1)) for i in range(4)]  # L1 error i + 1 at iteration i
    out = {"geometry": preds, "uncertainty": torch.ones_like(gt), "pred_logits": torch.zeros(1, 2, 3)}
    for adjust in (False, True):
        w = sequence_weights(4, 0.9, adjust_gamma=adjust)
        got = TwinsLoss(2, adjust_gamma=adjust)(out, geometry=gt, uncertainty=False)["geometry"]
        assert float(got) == pytest.approx(sum(wi * (i + 1) for i, wi in enumerate(w)))
    assert TwinsLoss(2).adjust_gamma is False  # the spec's plain gamma 0.9 by default
    assert Objective(num_classes=2, loss_options={"adjust_gamma": True}).loss.adjust_gamma is True
    with pytest.raises(TypeError, match="adjust_gamma"):
        TwinsLoss(2, adjust_gamma="yes")


def test_set_loss_num_masks_single_process():
    from twins_rt.train.losses import SetCriterion

    crit = SetCriterion(3, num_points=16)
    g = torch.Generator().manual_seed(0)
    out = {"pred_logits": torch.randn(2, 4, 4, generator=g), "pred_masks": torch.randn(2, 4, 8, 8, generator=g)}
    sem = torch.zeros(2, 8, 8, dtype=torch.long)
    sem[0, :4] = 1
    sem[1] = 255  # no target in the second image
    crit(out, sem)
    assert crit.num_masks_local == 2.0 and crit.num_masks == 2.0
    crit(out, torch.full((2, 8, 8), 255, dtype=torch.long))
    assert crit.num_masks_local == 0.0 and crit.num_masks == 1.0  # clamped as Mask2Former


# ----------------------------------------------------------------------------- training profile
def test_resolve_workers_auto_and_explicit(monkeypatch):
    from twins_rt.train.loop import resolve_workers

    assert resolve_workers(None, torch.device("cpu")) == 0
    assert resolve_workers(3, torch.device("cpu")) == 3
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert resolve_workers(None, torch.device("cuda")) == 8
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert resolve_workers(None, torch.device("cuda")) == 1
    assert resolve_workers(0, torch.device("cuda")) == 0


def test_train_profile_phases_add_up(tmp_path):
    """``benchmarks/train_profile.py`` times the real train_step by phase: the phases (matcher
    inside loss) account for the phased step, and its throughput follows the free-running step."""
    import json
    import subprocess
    import sys

    from _tiny_run import SCALE

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "tp.json"
    table = tmp_path / "tp.txt"
    proc = subprocess.run([sys.executable, str(root / "benchmarks" / "train_profile.py"), *SCALE, "--device", "cpu",
                           "--warmup", "1", "--measure", "2", "--json", str(out), "--torch-profile", str(table)],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(out.read_text())
    ph = r["phases_s"]
    assert {"data", "to_device", "forward", "loss", "backward", "optimizer", "matcher"} <= set(ph)
    assert all(v >= 0 for v in ph.values()) and ph["forward"] > 0 and ph["backward"] > 0
    assert 0 < ph["matcher"] <= ph["loss"]
    accounted = sum(v for k, v in ph.items() if k != "matcher")
    assert accounted <= r["phased_step_s"] and r["unaccounted_s"] < 0.25 * r["phased_step_s"]
    assert r["pairs_per_s"] == pytest.approx(r["batch_size"] / r["free_running_step_s"], rel=1e-2)
    assert r["workers"] == 0 and r["amp"] is False
    assert "Name" in table.read_text() and "phase" in proc.stdout
    assert not (tmp_path / "runs").exists()  # its run folder is a temporary one


def test_train_throughput_splits_a_resumed_log(tmp_path):
    """``benchmarks/train_throughput.py``: a log continued with --resume (its ``time`` restarts)
    gives one segment per process, with the steady rate after each segment's first record."""
    import json

    from _bench import load_benchmark

    tt = load_benchmark("train_throughput")
    # process 1: a 100 s first record (the compile), then 25 steps per 5 s; process 2: 25 steps per 10 s
    recs = [{"step": 25, "time": 100.0}, {"step": 50, "time": 105.0}, {"step": 75, "time": 110.0},
            {"step": 100, "time": 20.0}, {"step": 125, "time": 30.0}, {"step": 150, "time": 40.0}]
    log = tmp_path / "log.jsonl"
    log.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    out = tmp_path / "rate.json"
    tt.main([str(log), "--batch-size", "8", "--labels", "compiled,eager", "--json", str(out)])
    rows = json.loads(out.read_text())
    assert [r["label"] for r in rows] == ["compiled", "eager"]
    assert rows[0]["steady_pairs_per_s"] == pytest.approx(40.0) and rows[0]["first_record_s"] == 100.0
    assert rows[1]["steady_pairs_per_s"] == pytest.approx(20.0) and rows[1]["median_interval_pairs_per_s"] == pytest.approx(20.0)
    with pytest.raises(SystemExit):
        tt.main([str(log), "--batch-size", "0"])
    # a resumed process whose first record (a 200 s compile) comes later than the last one of the
    # process before: only start_step tells them apart
    recs = [{"step": 25, "time": 5.0, "start_step": 0}, {"step": 50, "time": 10.0, "start_step": 0},
            {"step": 75, "time": 200.0, "start_step": 50}, {"step": 100, "time": 205.0, "start_step": 50}]
    log.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    tt.main([str(log), "--batch-size", "8", "--json", str(out)])
    rows = json.loads(out.read_text())
    assert [(r["first_step"], r["last_step"]) for r in rows] == [(25, 50), (75, 100)]
    assert rows[1]["first_record_s"] == 200.0 and rows[1]["steady_pairs_per_s"] == pytest.approx(40.0)


def test_compiled_training_step_matches_eager(tmp_path, monkeypatch):
    """``TrainConfig.compile``: the student's forward and backward go through torch.compile
    (here dynamo + AOTAutograd without inductor, ``aot_eager``, to keep the CPU test short): the
    same step gives the same loss and the same (clipped) gradients as the eager step. (Not the
    updated weights: Adam's first step moves each weight by about lr * sign(grad), so a
    rounding-level difference in a near-zero gradient flips a whole step.)"""
    import torch._dynamo

    from twins_rt.train.loop import Trainer

    real = torch.compile
    compiled = []

    def aot_eager(model, **kw):
        compiled.append(model)
        return real(model, backend="aot_eager", fullgraph=True)

    results = {}
    for name, flag in (("eager", False), ("compiled", True)):
        monkeypatch.setattr(torch, "compile", aot_eager)
        torch._dynamo.reset()
        tr = Trainer(tiny_config(tmp_path, name, steps=1, compile=flag))
        batch = next(iter(tr.loader()))
        torch.manual_seed(0)
        rec = tr.train_step(batch)
        results[name] = (rec["loss"], {k: p.grad.clone() for k, p in tr.model.named_parameters() if p.grad is not None})
    assert len(compiled) == 1  # only the compile=True trainer compiled
    assert results["compiled"][0] == pytest.approx(results["eager"][0], rel=1e-4)
    grads_e, grads_c = results["eager"][1], results["compiled"][1]
    assert grads_e.keys() == grads_c.keys() and len(grads_e) > 50
    # per tensor relative, plus float32 noise of the largest gradient for tensors whose gradient
    # cancels to ~0 (a bias before GroupNorm: 3e-7 noise beside a 0.2 gradient elsewhere)
    noise = 1e-5 * max(float(g.abs().max()) for g in grads_e.values())
    for k, g in grads_e.items():
        scale = float(g.abs().max()) + 1e-12
        assert float((grads_c[k] - g).abs().max()) <= 1e-3 * scale + noise, k


def test_rng_state_restores_from_a_device_mapped_checkpoint():
    """``Trainer.load`` reads a checkpoint with ``map_location=<training device>``, which moves the
    saved RNG states to CUDA on a GPU; ``torch.set_rng_state`` takes only CPU byte tensors
    ("RNG state must be a torch.ByteTensor" on the first GPU resume). Every state goes through
    ``.cpu()``: emulated with tensors that only become valid states there."""
    from twins_rt.train.checkpoint import rng_state, set_rng_state

    class OnDevice:  # stands for a CUDA tensor: unusable until moved to the CPU
        def __init__(self, t):
            self.t = t

        def cpu(self):
            return self.t

    state = rng_state()
    want = torch.rand(3)
    moved = {**state, "torch": OnDevice(state["torch"]),
             "numpy": {**state["numpy"], "keys": OnDevice(state["numpy"]["keys"])}}
    set_rng_state(moved)
    assert torch.equal(torch.rand(3), want)


def test_cuda_rng_states_restore_on_a_machine_with_fewer_gpus(monkeypatch):
    """A checkpoint saved where 4 GPUs were visible resumes on a 1-GPU machine: the states of
    the GPUs it has are restored (to the CPU first), the others ignored (emulated CUDA calls)."""
    from twins_rt.train.checkpoint import rng_state, set_rng_state

    calls = []
    state = rng_state()  # before CUDA is emulated
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, i: calls.append((s.device.type, i)))
    set_rng_state({**state, "cuda": [torch.zeros(16, dtype=torch.uint8)] * 4})
    assert calls == [("cpu", 0)]
