"""The model under CUDA's autocast dtype policy, on the CPU (``twins_rt._amp_emulation``).

CUDA autocast returns GroupNorm, softmax, upsampling, ``sum``, ``exp`` and ``pow`` in
float32 where CPU autocast keeps half precision, so a dtype mix that breaks on the GPU
(``torch.lerp`` with a float32 hidden state and half gates did, in every fp16 / bf16 run)
passed every CPU test. These tests run every geometry x parsing x lookup path, forward and
backward, as the GPU would see it, with each kernel backend, in inference (the engine's
path) and in a training step (the trainer's: autocast forward, float32 loss).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

import twins_rt
from twins_rt._amp_emulation import POLICY_LISTS, emulate_cuda_autocast
from twins_rt.train.losses import TwinsLoss, semantic_to_targets

from test_model import NUM_CLASSES, SMALL

H, W = 64, 96


def test_emulation_gives_cuda_dtypes_and_restores_cpu_autocast():
    x = torch.randn(1, 8, 6, 6)
    w = torch.randn(8, 8, 3, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        cpu_gn = F.group_norm(F.conv2d(x, w, padding=1), 2).dtype
    assert cpu_gn == torch.bfloat16  # CPU autocast's own policy: the reason for the emulation
    with emulate_cuda_autocast() as table, torch.autocast("cpu", dtype=torch.bfloat16):
        y = F.conv2d(x, w, padding=1)
        assert y.dtype == torch.bfloat16  # lower_precision_fp
        assert F.group_norm(y, 2).dtype == torch.float32  # fp32
        assert F.layer_norm(y, (6,)).dtype == torch.float32
        assert F.interpolate(y, scale_factor=2, mode="bilinear").dtype == torch.float32
        assert y.softmax(1).dtype == torch.float32 and y.sum().dtype == torch.float32  # fp32_set_opt_dtype
        assert (y ** 2).dtype == torch.float32 and y.exp().dtype == torch.float32
        assert y.sum(dtype=torch.bfloat16).dtype == torch.bfloat16  # an explicit dtype wins
        assert torch.addcmul(y, y, y.float()).dtype == torch.float32  # promote
        assert torch.cat([y, y.float()], 1).dtype == torch.float32  # native promotion, no autocast cast
        assert y.relu().dtype == torch.bfloat16  # not listed: untouched
        assert y.double().exp().dtype == torch.float64  # float64 is never cast
        with pytest.raises(RuntimeError, match="expected dtype"):
            torch.lerp(F.group_norm(y, 2), y, y.sigmoid())  # the GPU failure, now seen on the CPU
    assert table["group_norm"] == "fp32" and table["conv2d"] == "lower_precision_fp"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert F.group_norm(F.conv2d(x, w, padding=1), 2).dtype == torch.bfloat16  # restored on exit


def test_policy_lists_match_the_installed_torch_header():
    header = Path(torch.__file__).parent / "include" / "ATen" / "autocast_mode.h"
    assert header.is_file(), f"torch ships ATen headers in its wheel; {header} is missing"
    text = header.read_text()
    macros = {"lower_precision_fp": "AT_FORALL_LOWER_PRECISION_FP", "fp32": "AT_FORALL_FP32",
              "fp32_set_opt_dtype": "AT_FORALL_FP32_SET_OPT_DTYPE", "promote": "AT_FORALL_PROMOTE"}
    for policy, macro in macros.items():
        body = re.search(rf"#define {macro}\(_\)(.*?)(?:\n\n|\n#)", text, re.S)
        assert body, f"{macro} not found in {header}"
        names = tuple(".".join(p.strip() for p in m.split(","))
                      for m in re.findall(r"_\((\w+(?:,\s*\w+)?)\)", body.group(1)))
        assert names == POLICY_LISTS[policy], f"{policy}: the header lists {names}"


def _model(geometry, parsing, corr_impl, backend):
    torch.manual_seed(0)
    model = twins_rt.create_model("atto", geometry=geometry, parsing=parsing, num_classes=NUM_CLASSES,
                                  backend=backend, corr_impl=corr_impl, **SMALL)
    return model


def _images(b=1):
    g = torch.Generator().manual_seed(2)
    return torch.rand(b, 3, H, W, generator=g), torch.rand(b, 3, H, W, generator=g)


PATHS = [("stereo", "semantic", "volume"), ("stereo", "instance", "fused"),
         ("flow", "semantic", "fused"), ("flow", "instance", "volume")]


@pytest.mark.parametrize("backend", ["torch", "warp", "opencl"])
@pytest.mark.parametrize("geometry,parsing,corr_impl", PATHS)
def test_inference_under_cuda_autocast_policy(geometry, parsing, corr_impl, backend):
    model = _model(geometry, parsing, corr_impl, backend).eval()
    t, s = _images()
    with emulate_cuda_autocast(), torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(t, s, iters=3)
    d = 1 if geometry == "stereo" else 2
    assert [p.shape for p in out["geometry"]] == [(1, d, H, W)] * 3
    for p in out["geometry"]:
        assert p.dtype == torch.float32 and torch.isfinite(p).all()
    assert out["uncertainty"].dtype == torch.float32 and (out["uncertainty"] > 0).all()
    assert torch.isfinite(out["pred_masks"].float()).all() and torch.isfinite(out["pred_logits"].float()).all()
    model.postprocess(out)


@pytest.mark.parametrize("backend", ["torch", "warp"])
@pytest.mark.parametrize("geometry,parsing,corr_impl", PATHS)
def test_training_step_under_cuda_autocast_policy(geometry, parsing, corr_impl, backend):
    model = _model(geometry, parsing, corr_impl, backend).train()
    t, s = _images()
    d = 1 if geometry == "stereo" else 2
    gt = torch.full((1, d, H, W), 2.0)
    valid = torch.ones(1, H, W, dtype=torch.bool)
    sem = torch.zeros(1, H, W, dtype=torch.int64)
    sem[:, H // 2:] = 2
    targets = semantic_to_targets(sem, NUM_CLASSES) if parsing == "semantic" else \
        [{"masks": torch.stack([sem[0] == 0, sem[0] == 2]), "labels": torch.tensor([1, 3])}]
    with emulate_cuda_autocast():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(t, s, iters=3)
        losses = TwinsLoss(NUM_CLASSES, num_points=256)(out, geometry=gt, valid=valid, parsing=targets)
        losses["loss"].backward()
    assert torch.isfinite(losses["loss"])
    grads = {n: p.grad for n, p in model.named_parameters() if p.requires_grad}
    missing = [n for n, g in grads.items() if g is None]
    assert not missing or all("teacher" in n for n in missing), f"no gradient reached {missing[:5]}"
    for name, g in grads.items():
        if g is not None:
            assert g.dtype == torch.float32 and torch.isfinite(g).all(), name


def test_parity_tool_runs_its_cpu_half(tmp_path):
    """``benchmarks/autocast_parity.py`` (run on the GPU machine against real CUDA autocast)
    works here on its CPU half: the traces it compares against are produced."""
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "parity.json"
    proc = subprocess.run([sys.executable, str(root / "benchmarks" / "autocast_parity.py"), "--cpu-only",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 3 and all(r["run"] == "cpu-emulated" for r in rows)
    assert all(r["module_calls"] > 100 and r["float32_outputs"] > 0 for r in rows)
