"""benchmarks/aoti_probe.py (decision D-54): a module holding the runtime's Warp custom op, under
an autocast entered inside its forward, exports, packages with AOTInductor, gives the module's
outputs back in process, and a fresh interpreter loads the package and runs it (the custom op
called back into twins_rt). A small module stands in for the profile's model, whose CPU package
takes minutes to build; the report is checked for success and for a failed step."""

from __future__ import annotations

import json

import torch
from torch import nn

from _bench import load_benchmark
from twins_rt.models.encoder import DepthwiseConv


class _Toy(nn.Module):
    """A 1x1 convolution, then ConvNeXt's depthwise convolution on Warp, then a residual."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.pw = nn.Conv2d(3, 8, 1)
        self.dw = DepthwiseConv.of(nn.Conv2d(8, 8, 7, padding=3, groups=8))
        self.dw.backends = {"depthwise_conv2d": "warp"}

    def forward(self, a: torch.Tensor, b: torch.Tensor, iters: int = 1) -> dict:
        x = self.pw(a - b)
        for _ in range(iters):
            x = x + self.dw(x)
        return {"out": x, "mean": [x.mean()]}


def test_a_module_with_the_warp_op_exports_packages_and_runs_in_a_fresh_process(tmp_path):
    mod = load_benchmark("aoti_probe")
    wrapped = mod.ExportedForward(_Toy(), device_type="cpu", dtype=torch.bfloat16, iters=2)
    g = torch.Generator().manual_seed(1)
    inputs = (torch.rand((1, 3, 9, 12), generator=g), torch.rand((1, 3, 9, 12), generator=g))
    report = mod.probe_module(wrapped, inputs, tmp_path / "toy.pt2", kernels={}, python=__import__("sys").executable,
                              timeout_s=300)
    assert "failed" not in report, report
    assert report["custom_ops"] == ["twins_rt.depthwise_conv2d.default"]
    with torch.no_grad():
        out = wrapped(*inputs)
    assert out["out"].dtype == torch.bfloat16  # the wrapper entered the autocast itself
    # the package computes the module's bfloat16 results, within two bfloat16 steps of the
    # largest value (inductor's fused kernels may round an intermediate differently)
    assert report["max_abs_diff"] <= 2 * 2**-7 * out["out"].float().abs().max().item()
    assert (tmp_path / "toy.pt2").stat().st_size > 0 and report["package_mb"] > 0
    assert report["run_ms"] > 0 and "graph_replay_ms" not in report and "graph_error" not in report  # CPU: no graph
    steps = ("import_s", "device_init_s", "load_s", "first_forward_s")
    assert report["fresh_wall_s"] >= sum(report[k] for k in steps) > 0
    # the package's contents by kind: the wrapper's shared library holds the compiled code
    assert report["package_contents"]["so"][0] == 1 and report["package_contents"]["so"][1] > 0
    assert isinstance(report["fresh_log"], list)
    assert report["load_s"] >= report["load_metadata_s"] + report["load_loader_s"] > 0

    # the same package given instead of built: loaded, compared and timed, no export or packaging
    again = mod.probe_module(wrapped, inputs, tmp_path / "toy.pt2", kernels={}, python=__import__("sys").executable,
                             timeout_s=300, existing=True)
    assert "failed" not in again and "export_s" not in again and "package_s" not in again, again
    assert again["package_from"] == str(tmp_path / "toy.pt2") and again["max_abs_diff"] == report["max_abs_diff"]
    assert again["fresh_wall_s"] > 0

    report.update(profile="toy", device="cpu", batch=1, size=[12, 9], precision="bf16", iters=2, target_s=15.0,
                  torch=torch.__version__)
    mod.write_report(report, tmp_path)
    text = (tmp_path / "aoti.md").read_text()
    assert "`twins_rt.depthwise_conv2d.default`" in text and "(met)" in text and "a call of the loaded package" in text
    assert json.loads((tmp_path / "aoti.json").read_text())["custom_ops"] == report["custom_ops"]


def test_a_failing_step_is_named_in_the_report(tmp_path, monkeypatch):
    """A step that raises ends the probe there: the report names the step and the error, and the
    markdown says so."""
    mod = load_benchmark("aoti_probe")

    def refuse(*_args, **_kwargs):
        raise RuntimeError("no C++ compiler for the wrapper\nsecond line")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", refuse)
    report = mod.probe_module(nn.Linear(3, 2), (torch.rand(1, 3),), tmp_path / "x.pt2", kernels={},
                              python="python3", timeout_s=10)
    assert report["failed"] == "package" and report["error"] == "RuntimeError: no C++ compiler for the wrapper"
    assert "export_s" in report and "package_s" not in report and "fresh_wall_s" not in report
    report.update(profile="x", device="cpu", batch=1, size=[3, 1], precision="fp32", iters=1, target_s=15.0,
                  torch=torch.__version__)
    mod.write_report(report, tmp_path)
    assert "**Failed at package:** RuntimeError: no C++ compiler" in (tmp_path / "aoti.md").read_text()


def test_a_given_package_is_the_file_or_the_one_in_an_engine_folder(tmp_path):
    import pytest

    mod = load_benchmark("aoti_probe")
    folder = tmp_path / "aot-package"
    folder.mkdir()
    (folder / "abc.json").write_text("{}")
    (folder / ".abc-tmp.pt2").write_bytes(b"")  # a build cut short: not a package
    with pytest.raises(ValueError, match="0 packages"):
        mod.find_package(folder)
    (folder / "abc.pt2").write_bytes(b"x")
    assert mod.find_package(folder) == folder / "abc.pt2" == mod.find_package(folder / "abc.pt2")
    (folder / "def.pt2").write_bytes(b"y")
    with pytest.raises(ValueError, match="2 packages"):
        mod.find_package(folder)
    with pytest.raises(ValueError, match="neither"):
        mod.find_package(tmp_path / "missing")
