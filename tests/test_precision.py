"""Half-precision weights cast once (``twins_rt.deploy.precision``): bit-identical to
autocast's per-call casts, under CUDA's autocast policy (emulated on the CPU), and fewer
dtype copies per forward (what a CUDA graph replays)."""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from twins_rt._amp_emulation import emulate_cuda_autocast
from twins_rt.deploy import InferenceEngine, build_model
from twins_rt.deploy.precision import precast_weights

from test_deploy import SMALL, _profile


class _CastCounter(TorchDispatchMode):
    """Counts dtype-changing copies (what autocast's casts dispatch to)."""

    def __init__(self) -> None:
        super().__init__()
        self.casts = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        name = str(func)
        if name.startswith(("aten.to.", "aten._to_copy", "aten.copy_")):
            src = args[1] if name.startswith("aten.copy_") else args[0]
            if isinstance(src, torch.Tensor) and isinstance(out, torch.Tensor) and src.dtype != out.dtype:
                self.casts += 1
        return out


def _run(model, x, counter=None):
    with emulate_cuda_autocast(), torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        if counter is None:
            return model(x, x.flip(-1), iters=3)
        with counter:
            return model(x, x.flip(-1), iters=3)


@pytest.mark.parametrize("geometry,parsing", [("stereo", "semantic"), ("flow", "instance")])
def test_precast_is_bit_identical_and_casts_less(geometry, parsing):
    torch.manual_seed(0)
    prof = _profile(geometry=geometry, parsing=parsing)
    model = build_model(prof, **SMALL).eval()
    fast = copy.deepcopy(model)
    n = precast_weights(fast, torch.bfloat16)
    assert n > 50
    assert fast.uncertainty.weight.dtype == torch.float32  # keep_fp32 subtree (runs outside autocast)
    assert all(p.dtype == torch.float32 for n_, p in fast.named_parameters() if "norm" in n_)
    x = torch.rand(1, 3, 64, 128, generator=torch.Generator().manual_seed(1))
    slow_count, fast_count = _CastCounter(), _CastCounter()
    ref, out = _run(model, x, slow_count), _run(fast, x, fast_count)
    for a, b in zip(ref["geometry"], out["geometry"]):
        assert torch.equal(a, b)
    for key in ("uncertainty", "pred_logits", "pred_masks"):
        assert torch.equal(ref[key], out[key]), key
    assert fast_count.casts < slow_count.casts - n // 2, (slow_count.casts, fast_count.casts)


def test_engine_precasts_a_copy_and_leaves_the_callers_model():
    torch.manual_seed(0)
    prof = _profile(precision="bf16")
    model = build_model(prof, **SMALL)
    eng = InferenceEngine(prof, model=model)
    assert eng.precast and eng.model is not model
    assert model.encoder.stem[0].weight.dtype == torch.float32
    assert eng.model.encoder.stem[0].weight.dtype == torch.bfloat16
    fp32 = InferenceEngine(_profile(), model=model)
    assert not fp32.precast and fp32.model is model
    with pytest.raises(ValueError, match="dtype must be"):
        precast_weights(model, torch.float32)
