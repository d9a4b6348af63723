"""The model's forward never waits for the host: the precondition of CUDA-graph capture.

Checked on the CPU through :mod:`twins_rt.deploy.sync_lint` (aten ops that sync on CUDA)
for every geometry x parsing x lookup path, and under each backend, with the tiny models
of the deployment tests. ``model.postprocess`` may sync (it returns variable-size instance
lists); it is not part of the captured forward.
"""

from __future__ import annotations

import pytest
import torch

from twins_rt.deploy import DeployProfile, build_model
from twins_rt.deploy.sync_lint import find_host_syncs

from test_deploy import SMALL


def test_lint_flags_the_syncs_it_claims_to():
    def syncing(x):
        a = x[x > 0.5]  # boolean mask
        b = torch.nonzero(x)
        c = torch.tensor([1.0, 2.0])  # from Python data
        return a.sum() + b.sum() + c.sum() + float(x.max())  # .item()

    _, sites = find_host_syncs(syncing, torch.rand(8))
    assert {"index", "nonzero", "lift_fresh", "_local_scalar_dense"} <= {s.op for s in sites}
    _, clean = find_host_syncs(lambda x: torch.where(x > 0.5, x, 0).sum() + x.repeat_interleave(2, output_size=16).sum(),
                               torch.rand(8))
    assert clean == []


@pytest.mark.parametrize("backend", ["torch", "warp", "opencl"])
@pytest.mark.parametrize("geometry,parsing,fused", [("stereo", "semantic", True), ("stereo", "instance", False),
                                                     ("flow", "instance", True), ("flow", "semantic", False)])
def test_forward_has_no_host_sync(geometry, parsing, fused, backend):
    prof = DeployProfile(name="t", backbone="tiny", size=(96, 64), iters=2, device="cpu", precision="fp32",
                         num_classes=3, geometry=geometry, parsing=parsing, fused_lookup=fused)
    torch.manual_seed(0)
    model = build_model(prof, **SMALL).eval()
    model.set_backend(backend)
    x = torch.rand(1, 3, 64, 96)
    with torch.inference_mode():
        out, sites = find_host_syncs(model, x, x.flip(-1), iters=2)
    assert sites == [], "\n".join(map(str, sites))
    assert out["geometry"][-1].shape[-2:] == (64, 96)
