"""The engine's AOTInductor packages (decision D-54): built at a shape's first call when the
folder has none, loaded by the next engine of the same profile, weights and card, rebuilt for
other weights (a package holds them as constants) and for a file that fails its SHA-256, and
refused where it cannot stand for the compiled forward. AOTInductor's own compile (minutes for
a whole model on the CPU) is stood in for by ``torch.export.save`` / ``load``: the packaging
itself is tested end to end on a small module in ``test_aoti_probe.py``."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from twins_rt import kernel_config
from twins_rt.deploy import DeployProfile, InferenceEngine
from twins_rt.deploy import aot_package
from twins_rt.models.encoder import DepthwiseConv


class _Toy(nn.Module):
    """A model with the engine's call, ``(target, source, iters) -> dict``, and ConvNeXt's
    depthwise convolution on Warp (a custom op in the package), seeded."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.pw = nn.Conv2d(3, 8, 1)
        self.dw = DepthwiseConv.of(nn.Conv2d(8, 8, 7, padding=3, groups=8))
        self.dw.backends = {"depthwise_conv2d": "warp"}

    def forward(self, target: torch.Tensor, source: torch.Tensor, iters: int = 1) -> dict:
        x = self.pw(target - source)
        steps = []
        for _ in range(iters):
            x = x + self.dw(x)
            steps.append(x.mean(1, keepdim=True))
        return {"geometry": steps, "features": x}


@pytest.fixture
def fast_packaging(monkeypatch):
    """An exported program saved and loaded as it is (what AOTInductor would compile), and a
    count of the packages built."""
    built = []

    def package(program, package_path):
        built.append(package_path)
        torch.export.save(program, package_path)
        return package_path

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", package)
    monkeypatch.setattr(aot_package, "load_package", lambda path, device: torch.export.load(str(path)).module())
    return built


def _profile(**kw) -> DeployProfile:
    return DeployProfile(**{**dict(name="aot-toy", size=(64, 32), iters=2, device="cpu", compile=True), **kw})


def _flat(out) -> list[torch.Tensor]:
    return torch.utils._pytree.tree_flatten(out)[0]


def test_a_package_is_built_once_then_loaded_and_gives_the_eager_outputs(tmp_path, fast_packaging):
    folder = tmp_path / "pk"
    first = InferenceEngine(_profile(), model=_Toy(0), aot_package=folder)
    t, s = first.example_inputs()
    out = first(t, s)
    shape = (1, 3, 32, 64)
    assert first.aot_loaded == {shape: False} and len(fast_packaging) == 1
    assert sorted(p.suffix for p in folder.iterdir()) == [".json", ".pt2"]  # no temporary file left
    for a, b in zip(_flat(out), _flat(first.eager(t, s)), strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    # the same model (weights) in a new engine: loaded, nothing built
    again = InferenceEngine(_profile(), model=first.model, aot_package=folder)
    out2 = again(t, s)
    assert again.aot_loaded == {shape: True} and len(fast_packaging) == 1
    for a, b in zip(_flat(out2), _flat(out), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    # another model (other weights): its own package, the first one left alone
    other = InferenceEngine(_profile(), model=_Toy(1), aot_package=folder)
    other(t, s)
    assert other.aot_loaded == {shape: False} and len(fast_packaging) == 2
    assert len(list(folder.glob("*.json"))) == 2
    # other trace-time kernel switches (the backend preference): another package too
    with kernel_config.kernel_config(backend_preference="torch"):
        switched = InferenceEngine(_profile(), model=first.model, aot_package=folder)
    switched(t, s)
    assert switched.aot_loaded == {shape: False} and len(fast_packaging) == 3


def test_a_package_that_fails_its_checksum_is_rebuilt_with_a_warning(tmp_path, fast_packaging):
    folder = tmp_path / "pk"
    first = InferenceEngine(_profile(), model=_Toy(0), aot_package=folder)
    t, s = first.example_inputs()
    first(t, s)
    pt2 = next(folder.glob("*.pt2"))
    data = bytearray(pt2.read_bytes())
    data[len(data) // 2] ^= 0xFF
    pt2.write_bytes(bytes(data))
    again = InferenceEngine(_profile(), model=first.model, aot_package=folder)
    with pytest.warns(UserWarning, match="does not match its SHA-256"):
        again(t, s)
    assert again.aot_loaded == {(1, 3, 32, 64): False} and len(fast_packaging) == 2


@pytest.mark.parametrize("kw, match", [
    (dict(compile=False), "needs compile = true and compile_regions = false"),
    (dict(compile_regions=True), "needs compile = true and compile_regions = false"),
])
def test_profiles_a_package_cannot_stand_for_are_refused(tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        InferenceEngine(_profile(**kw), model=torch.nn.Identity(), aot_package=tmp_path)


def test_a_package_and_a_compile_cache_together_are_refused(tmp_path):
    with pytest.raises(ValueError, match="not both"):
        InferenceEngine(_profile(), model=torch.nn.Identity(), aot_package=tmp_path / "a", compile_cache=tmp_path / "c")


def test_infer_refuses_a_package_without_a_compiled_profile(tmp_path, capsys):
    import cv2
    import numpy as np

    from twins_rt.cli import main

    img = tmp_path / "a.png"
    cv2.imwrite(str(img), np.zeros((32, 64, 3), np.uint8))
    assert main(["infer", "--left", str(img), "--right", str(img), "--aot-package", str(tmp_path / "p"),
                 "--device", "cpu", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"twins-rt infer: error: --aot-package {tmp_path / 'p'}: needs a --profile with compile = true "
                   "and compile_regions = false (none given)"], err
    assert not (tmp_path / "out").exists() and not (tmp_path / "p").exists()
    # a compiled profile, but no weights: every start would build a new package
    toml = tmp_path / "c.toml"
    toml.write_text(_profile().to_toml())
    assert main(["infer", "--profile", str(toml), "--left", str(img), "--right", str(img), "--aot-package",
                 str(tmp_path / "p"), "--out", str(tmp_path / "out")]) == 2
    assert "needs --weights (a package holds the weights" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "p").exists()


def test_the_host_key_reads_the_cpu_without_compiling(monkeypatch):
    """The host part of a package's key comes from ``/proc/cpuinfo`` (model and a digest of the
    feature flags), not from inductor's ISA probe, which compiles test programs at every start
    on a fresh cache; the same host gives the same key."""
    import torch._inductor.cpu_vec_isa as isa

    monkeypatch.setattr(isa, "pick_vec_isa", lambda: pytest.fail("the ISA probe ran"))
    first = aot_package.host_cpu()
    assert first == aot_package.host_cpu() and " | flags " in first


class _FakeLoader:
    """torch's package loader class with a package's metadata and a record of its construction."""

    made: list = []

    def __init__(self, *args) -> None:
        _FakeLoader.made.append(args)

    @staticmethod
    def load_metadata_from_package(path, model):
        return dict(_FakeLoader.meta)

    def run(self, *args):
        raise AssertionError("not run here")


@pytest.mark.parametrize("meta,match", [({"AOTI_DEVICE_KEY": "cuda", "AOTI_COMPUTE_CAPABILITY": "90"},
                                         "built for 'cuda', not 'cpu'"),
                                        ({}, "built for 'an unnamed device'")])
def test_a_package_for_another_device_is_refused_naming_the_file(tmp_path, monkeypatch, meta, match):
    monkeypatch.setattr(_FakeLoader, "meta", meta, raising=False)
    monkeypatch.setattr(torch._C._aoti, "AOTIModelPackageLoader", _FakeLoader)
    _FakeLoader.made = []
    with pytest.raises(ValueError, match=match) as err:
        aot_package.load_package(tmp_path / "x.pt2", torch.device("cpu"))
    assert "x.pt2" in str(err.value) and not _FakeLoader.made  # refused before the library is loaded


def test_a_package_loads_through_the_loader_class_single_threaded(tmp_path, monkeypatch):
    """The runner wraps torch's loader class made for the package, model ``model``, single-threaded
    (a CUDA-graph capture refuses the threaded runner's event queries), CPU index -1; the
    public ``aoti_load_package`` (whose ISA probe compiles) is not called."""
    monkeypatch.setattr(_FakeLoader, "meta", {"AOTI_DEVICE_KEY": "cpu"}, raising=False)
    monkeypatch.setattr(torch._C._aoti, "AOTIModelPackageLoader", _FakeLoader)
    monkeypatch.setattr(torch._inductor, "aoti_load_package", lambda *a, **k: pytest.fail("public loader used"))
    _FakeLoader.made = []
    runner = aot_package.load_package(tmp_path / "x.pt2", torch.device("cpu"))
    assert _FakeLoader.made == [(str(tmp_path / "x.pt2"), "model", True, 1, -1)]
    assert callable(runner)


_AUTOCAST_CHILD = r'''
import sys
import torch
from torch import nn
from twins_rt.deploy import aot_package


@torch.library.custom_op("twins_rt_test::gram", mutates_args=())
def gram(x: torch.Tensor) -> torch.Tensor:  # its body runs an op on autocast's lists
    return torch.mm(x, x.t())


@gram.register_fake
def _(x):
    return x.new_empty((x.shape[0], x.shape[0]))


class Island(nn.Module):  # a float32 island of a half-precision model, as the correlation is
    def forward(self, x):
        return {"gram": gram(x) * 2.0 + 1.0}


x = torch.rand((64, 32), generator=torch.Generator().manual_seed(0))
with torch.no_grad():
    expected = Island()(x)["gram"]
    path = aot_package.package_program(torch.export.export(Island(), (x,)), __import__("pathlib").Path(sys.argv[1]))
    runner = aot_package.load_package(path, torch.device("cpu"))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = runner(x)["gram"]
        got2 = runner(x)["gram"]
assert got.dtype == torch.float32, got.dtype
torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
torch.testing.assert_close(got2, expected, rtol=1e-5, atol=1e-5)
print("ok")
'''


# a fresh process that only loads the package the child above built (the deployment's path)
_LOAD_CHILD = _AUTOCAST_CHILD.split("x = torch.rand", 1)[0] + r'''
HEAVY = ("torch._dynamo", "timm", "twins_rt.deploy.engine", "torch.export.pt2_archive")
x = torch.rand((64, 32), generator=torch.Generator().manual_seed(0))
runner = aot_package.load_package(__import__("pathlib").Path(sys.argv[1]), torch.device("cpu"))
loaded = sorted(m for m in HEAVY if m in sys.modules)
with torch.no_grad():
    got = runner(x)["gram"]
torch.testing.assert_close(got, Island()(x)["gram"], rtol=1e-5, atol=1e-5)
# a custom op's first call imports dynamo (torch wraps its kernels in _disable_dynamo)
print(loaded, sorted(m for m in HEAVY if m in sys.modules))
'''


def test_a_loaded_package_runs_with_autocast_off_inside_a_callers_autocast(tmp_path):
    """A package called inside an autocast (the engine's half-precision context) computes what
    it was built to: its custom op's body, called back through the dispatcher, is not autocast
    again (decision D-64). Without the runner's guard the op's ``mm`` comes back in bfloat16
    into a buffer planned for float32 and the process reads past it (a corrupted heap on the
    CPU, an illegal memory access on CUDA), so this runs in a child process."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "inductor"),
               PYTHONPATH=os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")])))
    res = subprocess.run([sys.executable, "-c", _AUTOCAST_CHILD, str(tmp_path / "island.pt2")], env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and res.stdout.strip().endswith("ok"), res.stderr[-3000:]
    # loading it in a fresh process imports neither dynamo nor the model nor torch's archive
    # package; running it, dynamo (a custom op's first call) and nothing else of them (D-73)
    res = subprocess.run([sys.executable, "-c", _LOAD_CHILD, str(tmp_path / "island.pt2")], env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and res.stdout.strip().endswith("[] ['torch._dynamo']"), (res.stdout[-500:],
                                                                                        res.stderr[-3000:])


def test_a_deferred_model_is_built_only_where_no_package_stands_for_it(tmp_path, fast_packaging):
    """With a :class:`DeferredModel` (D-74) the package's key is its configuration and weights'
    checksum: the engine builds the model for a shape without a package (and for ``eager``),
    and an engine whose package loads never builds it; other weights get their own package;
    without a package folder the model is built at once."""
    from twins_rt._state import state_checksum
    from twins_rt.deploy.engine import DeferredModel
    from twins_rt.models.config import TwinsConfig

    folder, builds = tmp_path / "pk", []

    def deferred(seed: int) -> DeferredModel:
        def build():
            builds.append(seed)
            return _Toy(seed)
        return DeferredModel(build, TwinsConfig(), state_checksum(_Toy(seed).state_dict()))

    first = InferenceEngine(_profile(), model=deferred(0), aot_package=folder)
    assert not first.model_built and builds == []
    t, s = first.example_inputs()
    shape = (1, 3, 32, 64)
    out = first(t, s)
    assert builds == [0] and first.model_built and first.aot_loaded == {shape: False}
    again = InferenceEngine(_profile(), model=deferred(0), aot_package=folder)
    out2 = again(t, s)
    assert builds == [0] and not again.model_built and again.aot_loaded == {shape: True}
    for a, b in zip(_flat(out2), _flat(out), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)
    other = InferenceEngine(_profile(), model=deferred(1), aot_package=folder)
    other(t, s)
    assert builds == [0, 1] and other.aot_loaded == {shape: False} and len(fast_packaging) == 2
    for a, b in zip(_flat(again.eager(t, s)), _flat(out), strict=True):  # eager needs the model: built now
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert builds == [0, 1, 0] and again.model_built
    plain = InferenceEngine(_profile(compile=False), model=deferred(2))
    assert plain.model_built and builds == [0, 1, 0, 2]
    # built by eager (inside inference mode) first, then a shape without a package: it exports
    # (a parameter made in inference mode could not be traced)
    late = InferenceEngine(_profile(), model=deferred(3), aot_package=folder)
    late.eager(t, s)
    assert late.model_built and not late.model.pw.weight.is_inference()
    late(t, s)
    assert late.aot_loaded == {shape: False}
    # built lazily, the model is prepared as an eager engine's: eval mode, precast (bf16)
    half = InferenceEngine(_profile(precision="bf16"), model=deferred(4), aot_package=tmp_path / "pk16")
    assert not half.model_built
    with torch.inference_mode():  # a caller's inference mode does not reach the build
        built_model = half.model
    assert built_model.pw.weight.dtype == torch.bfloat16 and not built_model.training
    assert not built_model.pw.weight.is_inference()
    with pytest.raises(ValueError, match="not both"):
        InferenceEngine(_profile(), model=deferred(0), weights=tmp_path / "w.pt", aot_package=folder)


def test_infer_with_a_package_builds_no_model_and_postprocesses_from_the_configuration(tmp_path, monkeypatch,
                                                                                         fast_packaging):
    """``infer --aot-package``: the first start builds the model and its package; the next start
    loads the package and never builds the model (no timm import needed), and its outputs,
    segmentation included (postprocessed from the model's configuration), are the first's."""
    import cv2
    import numpy as np

    from twins_rt.cli import main
    from twins_rt.deploy import engine as engine_mod

    g = np.random.default_rng(0)
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    for path in (left, right):
        cv2.imwrite(str(path), g.integers(0, 255, (32, 64, 3), dtype=np.uint8))
    model = engine_mod.build_model(_profile(backbone="atto"))
    weights = tmp_path / "w.pt"
    torch.save(model.state_dict(), weights)
    toml = tmp_path / "p.toml"
    toml.write_text(_profile(backbone="atto", iters=2).to_toml())
    built = []
    real = engine_mod.build_model
    monkeypatch.setattr(engine_mod, "build_model", lambda *a, **k: built.append(1) or real(*a, **k))
    import twins_rt.deploy.infer as infer_mod
    monkeypatch.setattr(infer_mod, "build_model", engine_mod.build_model)
    args = ["infer", "--profile", str(toml), "--weights", str(weights), "--left", str(left), "--right", str(right),
            "--aot-package", str(tmp_path / "pk"), "--outputs", "npy,seg"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert built and len(fast_packaging) == 1
    built.clear()
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert built == [] and len(fast_packaging) == 1
    import json
    assert [json.loads((tmp_path / d / "infer.json").read_text())["model_built"] for d in "ab"] == [True, False]
    # other weights of the same architecture: the checksum of the file's tensors keys another package
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    torch.save(model.state_dict(), weights)
    assert main([*args, "--out", str(tmp_path / "c")]) == 0
    assert built and len(fast_packaging) == 2
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir()) and "semantic.png" in names
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes() or name.endswith(".json"), name


def test_model_config_is_the_config_of_the_model_build_model_makes():
    """:func:`model_config` (a deferred model's key and postprocessing) equals the built model's
    configuration for every shipped profile, with and without overrides."""
    from pathlib import Path

    from twins_rt.deploy import load_profile
    from twins_rt.deploy.engine import build_model, model_config

    shipped = sorted((Path(__file__).resolve().parents[1] / "profiles").glob("*.toml"))
    assert len(shipped) >= 4
    for path in shipped:
        prof = load_profile(path)
        for overrides in ({}, {"decoder_layers": 2, "uncertainty_k": 4}):
            with torch.device("meta"):
                model = build_model(prof, **overrides)
            assert model.config == model_config(prof, **overrides), (path.name, overrides)


def test_postprocess_outputs_reads_the_configurations_instance_settings():
    """:func:`postprocess_outputs` (what a deferred engine postprocesses with) keeps the
    configuration's ``instance_topk`` and ``thing_classes``: only thing classes come back."""
    import dataclasses

    from twins_rt.models.config import TwinsConfig
    from twins_rt.models.mask2former import postprocess_outputs

    gen = torch.Generator().manual_seed(0)
    out = {"pred_logits": torch.randn((1, 6, 4), generator=gen), "pred_masks": torch.randn((1, 6, 4, 5), generator=gen)}
    config = dataclasses.replace(TwinsConfig(parsing="instance", num_classes=3), instance_topk=5, thing_classes=(1,))
    got = postprocess_outputs(config, out)["instances"][0]
    assert got["masks"].shape[1:] == (16, 20) and len(got["labels"]) <= 5 and set(got["labels"].tolist()) <= {1}
    semantic = postprocess_outputs(TwinsConfig(num_classes=3), out)["semantic"]
    assert semantic.shape == (1, 16, 20) and semantic.max() < 3
