"""twins_rt/kernel_config.py: the one reader of the kernel switches, its overrides, and the
deployment profile's ``[kernels]`` table that feeds it (profile, engine, tune)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from twins_rt import kernel_config as kc
from twins_rt.deploy import DeployProfile, ProfileError, load_profile, profile_from_dict

ROOT = Path(__file__).resolve().parents[1]

# (field, variable, a value the variable takes, what it reads as, a bad value)
ENV_CASES = [
    ("tile_block_dim", "TWINS_RT_TILE_BLOCK_DIM", "256", 256, "200"),
    ("warp_mathdx", "TWINS_RT_WARP_MATHDX", "1", True, "yes"),
    ("recorded_launches", "TWINS_RT_WARP_RECORDED_LAUNCH", "0", False, "off"),
    ("pairwise_forward", "TWINS_RT_PAIRWISE_FORWARD", "simt", "simt", "fast"),
    ("stereo_forward", "TWINS_RT_STEREO_FORWARD", "pooled", "pooled", "tiled"),
    ("stereo_backward", "TWINS_RT_STEREO_BACKWARD", "rows", "rows", "atomic"),
    ("deform_forward", "TWINS_RT_DEFORM_FORWARD", "channels", "channels", "fast"),
    ("attention_forward", "TWINS_RT_ATTENTION_FORWARD", "simt", "simt", "wide"),
    ("attention_backward", "TWINS_RT_ATTENTION_BACKWARD", "simt", "simt", "fast"),
    ("dwconv_forward", "TWINS_RT_DWCONV_FORWARD", "rows", "rows", "tiles"),
    ("opencl_device", "TWINS_RT_OPENCL_DEVICE", "2", 2, "-1"),
    ("eager_custom_op", "TWINS_RT_EAGER_CUSTOM_OP", "1", True, "yes"),
]


@pytest.fixture
def fresh(monkeypatch):
    """A config module with nothing read, fixed or overridden yet (its state restored after)."""
    for name in ("_PROCESS_VALUES", "_FIXED"):
        monkeypatch.setattr(kc, name, {})
    monkeypatch.setattr(kc, "_OVERRIDES", [])
    for s in kc.SWITCHES.values():
        if s.env:
            monkeypatch.delenv(s.env, raising=False)
    return monkeypatch


def test_defaults_are_the_documented_ones(fresh):
    assert kc.current() == kc.KernelConfig()
    assert kc.current() == kc.KernelConfig(tile_block_dim=128, warp_mathdx=False, recorded_launches=True,
                                           pairwise_forward="wide", stereo_forward="gather",
                                           stereo_backward="auto", deform_forward="split4x2", attention_forward="tile",
                                           attention_backward="tile", dwconv_forward="rows",
                                           kernel_bundle=None, opencl_platform="",
                                           opencl_device=None)


@pytest.mark.parametrize("field,env,raw,value,bad", ENV_CASES, ids=[c[0] for c in ENV_CASES])
def test_each_variable_is_read_and_a_bad_value_named(fresh, field, env, raw, value, bad):
    assert kc.SWITCHES[field].env == env
    fresh.setenv(env, raw)
    assert kc.get(field) == value and getattr(kc.current(), field) == value
    fresh.setenv(env, bad)
    kc.reload()
    with pytest.raises(kc.KernelConfigError, match=f"^{env} must be .*, got '{bad}'$"):
        kc.get(field)


def test_messages_match_the_old_readers(fresh):
    """The variables' error texts are the ones the scattered readers gave (tests and users grep them)."""
    fresh.setenv("TWINS_RT_TILE_BLOCK_DIM", "200")
    with pytest.raises(ValueError, match="TWINS_RT_TILE_BLOCK_DIM must be '128' or '256', got '200'"):
        kc.get("tile_block_dim")
    fresh.setenv("TWINS_RT_OPENCL_DEVICE", "abc")
    with pytest.raises(ValueError, match="TWINS_RT_OPENCL_DEVICE must be a non-negative integer device index"):
        kc.get("opencl_device")


def test_process_switches_are_read_once(fresh):
    """``process`` policy: the environment is read at first use; a later change counts only
    after reload()."""
    fresh.setenv("TWINS_RT_WARP_RECORDED_LAUNCH", "0")
    assert kc.get("recorded_launches") is False
    fresh.setenv("TWINS_RT_WARP_RECORDED_LAUNCH", "1")
    assert kc.get("recorded_launches") is False
    kc.reload()
    assert kc.get("recorded_launches") is True


def test_call_switches_are_read_at_every_lookup(fresh, tmp_path):
    """``call`` policy: the bundle folders and the OpenCL choice follow the environment at once."""
    fresh.setenv("TWINS_RT_KERNEL_BUNDLE", f"{tmp_path / 'a'}:{tmp_path / 'b'}")
    assert kc.get("kernel_bundle") == (tmp_path / "a", tmp_path / "b")
    for off in ("off", "OFF", "0", "none"):
        fresh.setenv("TWINS_RT_KERNEL_BUNDLE", off)
        assert kc.get("kernel_bundle") == ()
    fresh.setenv("TWINS_RT_OPENCL_PLATFORM", "  pocl ")
    assert kc.get("opencl_platform") == "pocl"
    fresh.delenv("TWINS_RT_KERNEL_BUNDLE")
    assert kc.get("kernel_bundle") is None


def test_override_wins_and_is_restored(fresh):
    fresh.setenv("TWINS_RT_PAIRWISE_FORWARD", "simt")
    with kc.kernel_config(pairwise_forward="tile", recorded_launches=False) as cfg:
        assert cfg.pairwise_forward == "tile" and cfg.recorded_launches is False
        assert kc.get("pairwise_forward") == "tile"
        with kc.kernel_config(pairwise_forward="simt"):
            assert kc.get("pairwise_forward") == "simt" and kc.get("recorded_launches") is False
        with kc.kernel_config(pairwise_forward="tile"):  # an equal layer: its exit must not pop the outer one
            pass
        assert kc.get("pairwise_forward") == "tile" and kc.get("recorded_launches") is False
    assert kc.get("pairwise_forward") == "simt" and kc.get("recorded_launches") is True
    with pytest.raises(RuntimeError), kc.kernel_config(recorded_launches=False):
        raise RuntimeError("inside")
    assert kc.get("recorded_launches") is True  # restored after an error too


@pytest.mark.parametrize("overrides,match", [
    ({"tile_block_dim": 200}, "tile_block_dim must be 128 or 256, got 200"),
    ({"tile_block_dim": True}, "tile_block_dim must be 128 or 256, got True"),
    ({"recorded_launches": 1}, "recorded_launches must be true or false, got 1"),
    ({"pairwise_forward": "fast"}, "pairwise_forward must be 'wide', 'px4', 'tile' or 'simt', got 'fast'"),
    ({"opencl_device": -1}, "opencl_device must be None or a non-negative integer, got -1"),
    ({"turbo": True}, "turbo is not a kernel switch"),
])
def test_override_rejects_bad_values(fresh, overrides, match):
    with pytest.raises(kc.KernelConfigError, match=match):
        with kc.kernel_config(**overrides):
            pass
    assert kc.current() == kc.KernelConfig()


def test_load_switches_are_fixed_at_first_use(fresh):
    """``load`` policy: an override before the Warp modules load decides the block size; after
    fix(), the same value may be named again, another one is refused with the remedy."""
    with kc.kernel_config(tile_block_dim=256):
        assert kc.fix("tile_block_dim") == 256
    assert kc.get("tile_block_dim") == 256 and kc.fixed() == {"tile_block_dim": 256}
    fresh.setenv("TWINS_RT_TILE_BLOCK_DIM", "128")
    kc.reload()
    assert kc.get("tile_block_dim") == 256  # fixed: the environment no longer counts
    with kc.kernel_config(tile_block_dim=256):
        pass
    with pytest.raises(kc.KernelConfigError, match="tile_block_dim is fixed at 256 .* TWINS_RT_TILE_BLOCK_DIM"):
        with kc.kernel_config(tile_block_dim=128):
            pass
    with pytest.raises(kc.KernelConfigError, match="only tile_block_dim, warp_mathdx are fixed"):
        kc.fix("recorded_launches")


def test_warp_fixes_the_block_size_at_the_first_module_load():
    """In a fresh process an override entered before the first Warp call sets the tile
    modules' block size; the variable keeps working as before; a bad value marks Warp
    unavailable instead of raising at import."""
    code = ("from twins_rt.kernel_config import kernel_config; from twins_rt.ops import _warp_runtime as rt\n"
            "with kernel_config(tile_block_dim=256):\n"
            "    rt.kernels('corr_volume')\n"
            "print(rt.tile_block_dim(), rt.kernels('corr_volume').__name__)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("TWINS_RT_")}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.stdout.split() == ["256", "twins_rt.kernels.warp.corr_volume"], out.stderr[-2000:]


# ----------------------------------------------------------------------------- profile [kernels]
def test_profile_kernels_table_round_trips(tmp_path):
    prof = profile_from_dict({"name": "k", "device": "cpu",
                              "kernels": {"tile_block_dim": 256, "warp_mathdx": True, "recorded_launches": False,
                                          "pairwise_forward": "simt"}})
    text = prof.to_toml()
    assert "\n[kernels]\n" in text and "tile_block_dim = 256" in text and 'pairwise_forward = "simt"' in text
    path = tmp_path / "k.toml"
    path.write_text(text)
    again = load_profile(path)
    assert again == prof and again.kernels["warp_mathdx"] is True
    plain = profile_from_dict({"name": "plain", "device": "cpu"})
    assert "[kernels]" not in plain.to_toml() and plain.kernels == {}  # optional: old profiles unchanged


@pytest.mark.parametrize("table,match", [
    ({"turbo": True}, "key 'kernels.turbo' is not a kernel switch; valid keys are"),
    ({"kernel_bundle": ["/x"]}, "key 'kernels.kernel_bundle' is not a kernel switch"),  # not per profile
    ({"tile_block_dim": 64}, "key 'kernels.tile_block_dim' must be 128 or 256, got 64"),
    ({"tile_block_dim": "256"}, "key 'kernels.tile_block_dim' must be 128 or 256, got '256'"),
    ({"recorded_launches": "no"}, "key 'kernels.recorded_launches' must be true or false, got 'no'"),
    ({"pairwise_forward": "fast"}, "key 'kernels.pairwise_forward' must be 'wide', 'px4', 'tile' or 'simt', got 'fast'"),
])
def test_profile_kernels_table_is_validated(tmp_path, table, match):
    path = tmp_path / "bad.toml"
    path.write_text(profile_from_dict({"name": "bad", "device": "cpu"}).to_toml() + "\n[kernels]\n"
                    + "\n".join(f"{k} = {v!r}".replace("'", '"').replace("True", "true") for k, v in table.items()))
    with pytest.raises(ProfileError, match=f"^{re.escape(str(path))}: {match}"):
        load_profile(path)
    with pytest.raises(ProfileError, match="kernels"):
        DeployProfile(name="direct", device="cpu", kernels=table)


def test_engine_applies_the_kernels_table():
    """The engine's calls run inside the profile's overrides, and only there."""
    from twins_rt.deploy.engine import InferenceEngine

    seen = []

    class Probe(torch.nn.Module):
        def forward(self, target, source, iters):
            seen.append((kc.get("pairwise_forward"), kc.get("recorded_launches")))
            return {"geometry": [target[:, :1]]}

    prof = profile_from_dict({"name": "k", "device": "cpu", "kernels": {"pairwise_forward": "simt",
                                                                          "recorded_launches": False}})
    before = (kc.get("pairwise_forward"), kc.get("recorded_launches"))
    engine = InferenceEngine(prof, model=Probe(), device="cpu")
    x = torch.rand(1, 3, 32, 32)
    engine(x, x)
    engine.eager(x, x)
    assert seen == [("simt", False), ("simt", False)]
    assert (kc.get("pairwise_forward"), kc.get("recorded_launches")) == before


def test_engine_refuses_a_block_size_this_process_cannot_change():
    from twins_rt.deploy.engine import InferenceEngine
    from twins_rt.ops import _warp_runtime as rt

    other = 256 if rt.tile_block_dim() == 128 else 128  # tile_block_dim() fixes it for this process
    prof = profile_from_dict({"name": "wide", "device": "cpu", "kernels": {"tile_block_dim": other}})
    with pytest.raises(ValueError, match=r"profile 'wide': \[kernels\] tile_block_dim is fixed at"):
        InferenceEngine(prof, model=torch.nn.Identity(), device="cpu")


# ----------------------------------------------------------------------------- tune
def test_tune_lists_the_kernel_knobs():
    from twins_rt.deploy import tune

    prof = profile_from_dict({"name": "t", "device": "cpu"})
    space = dict(tune.knob_space(prof, device=torch.device("cpu"), try_compile=False))
    assert space["kernels.recorded_launches"] == [True, False]
    assert space["kernels.pairwise_forward"] == ["wide", "px4", "tile", "simt"]
    # the switches fixed at module load are not searched in one process, and say why
    assert "kernels.tile_block_dim" not in space and "kernels.warp_mathdx" not in space
    skipped = tune.skipped_knobs(torch.device("cpu"))
    assert set(skipped) == {"kernels.tile_block_dim", "kernels.warp_mathdx"}
    assert "TWINS_RT_TILE_BLOCK_DIM=256 twins-rt build-kernels" in skipped["kernels.tile_block_dim"]
    assert "--mathdx" in skipped["kernels.warp_mathdx"]
    # every knob tune may try is a key a profile takes, with values it accepts
    for knob, values in tune.KERNEL_KNOBS.items():
        for v in values:
            assert tune._apply(prof, knob, v).kernels == {knob.split(".", 1)[1]: v}
    assert tune._current(prof, "kernels.pairwise_forward") == kc.get("pairwise_forward")


def test_build_kernels_takes_the_old_module_names():
    pytest.importorskip("warp")
    from twins_rt._kernel_loader import WARP_MODULE_ALIASES
    from twins_rt.ops import _aot

    names = _aot.kernel_module_names()
    assert set(WARP_MODULE_ALIASES.values()) <= set(names) and not set(WARP_MODULE_ALIASES) & set(names)
    assert _aot.parse_modules("gemm,linear_attention,pairwise_tile") == (
        "corr_volume", "linear_attention", "pairwise_sqdiff_linear_tile")
    assert _aot.parse_modules("lookup,corr_lookup,fused,fused_tile,pairwise") == (
        "corr_lookup", "corr_lookup_fused", "corr_lookup_fused_tile", "pairwise_sqdiff")
    with pytest.raises(ValueError, match="--modules: expected names from corr_lookup,"):
        _aot.parse_modules("gemmm")


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports (``from a import b`` counts as ``a`` and ``a.b``), at any depth."""
    import ast

    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return found


def test_the_bundle_code_and_the_launch_path_import_one_way():
    """_warp_runtime -> _aot -> _warp_modules -> kernel_config: nothing imports back up."""
    ops = ROOT / "twins_rt" / "ops"
    runtime, aot, modules = (_imports(ops / f"{n}.py") for n in ("_warp_runtime", "_aot", "_warp_modules"))
    assert "twins_rt.ops._aot" in runtime and "twins_rt.ops._warp_modules" in aot
    assert not {"twins_rt.ops._warp_runtime"} & (aot | modules)
    assert not {"twins_rt.ops._aot", "twins_rt.ops._warp_runtime"} & modules
    config = _imports(ROOT / "twins_rt" / "kernel_config.py")
    assert not any(m.startswith("twins_rt.") for m in config), config  # the lowest layer: no twins_rt imports


def test_tune_searches_the_kernel_knobs():
    """``knobs=("kernels",)``: the run-time switches are tried (both kernels agree with the
    reference), the fixed ones are reported as not tried with the reason, and the process's
    own switches are as before afterwards."""
    from twins_rt.deploy.tune import tune

    small = dict(backbone="atto", pixel_decoder_layers=1, decoder_layers=1, decoder_dim=32, num_queries=4,
                 decoder_heads=2, pixel_decoder_ffn=64, decoder_ffn=64, uncertainty_k=2, hidden_dim=16,
                 uncertainty_hidden=8)  # test_deploy.py's small model
    prof = DeployProfile(name="k", backbone="tiny", size=(128, 64), iters=2, device="cpu", num_classes=3,
                         backends={"pairwise_sqdiff_linear": "warp", "corr_lookup_fused": "warp"})
    before = kc.current()
    result = tune(prof, device="cpu", passes=1, warmup=0, runs=1, progress=False, model_overrides=small,
                  knobs=("kernels",))
    by_knob = {t.knob: t for t in result.trials}
    run_time = ("kernels.recorded_launches", "kernels.pairwise_forward", "kernels.stereo_forward",
                "kernels.stereo_backward", "kernels.deform_forward", "kernels.attention_forward",
                "kernels.attention_backward", "kernels.dwconv_forward")
    assert set(by_knob) == {"start", *run_time, "kernels.tile_block_dim", "kernels.warp_mathdx"}
    for knob in run_time:
        t = by_knob[knob]
        assert not t.error and t.accepted and t.settings["kernels"][knob.split(".")[1]] == t.value, t
    for knob in ("kernels.tile_block_dim", "kernels.warp_mathdx"):
        assert by_knob[knob].value == "not tried" and "fixed once Warp loads" in by_knob[knob].error
    assert kc.current() == before


def test_the_backend_preference_and_the_eager_custom_op_switch_are_read_here(fresh):
    """Every ``TWINS_RT_*`` switch the ops read goes through the config: the auto selection's
    preference (its names are the registry's to check) and the eager custom-op path."""
    from twins_rt.ops import _registry, _wiring

    assert kc.get("backend_preference") is None
    fresh.setenv("TWINS_RT_BACKEND", " opencl ")
    assert kc.get("backend_preference") == "opencl"  # read at every dispatch
    fresh.setenv("TWINS_RT_BACKEND", "nope")
    with pytest.raises(ValueError, match="TWINS_RT_BACKEND must be one of"):
        _registry.select_backend("corr_volume", None, torch.device("cpu"), torch.float32)
    fresh.delenv("TWINS_RT_BACKEND")
    with kc.kernel_config(backend_preference="torch"):
        assert _registry.select_backend("corr_volume", None, torch.device("cpu"), torch.float32).name == "torch"
    assert _wiring._eager_via_custom_op() is False
    with kc.kernel_config(eager_custom_op=True):
        assert _wiring._eager_via_custom_op() is True
    for path in ("ops/_registry.py", "ops/_wiring.py"):
        src = (ROOT / "twins_rt" / path).read_text()
        assert 'os.environ.get(ENV_VAR' not in src and "env_choice(" not in src, path
