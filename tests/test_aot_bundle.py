"""Kernel bundles: ``twins-rt build-kernels`` (NVRTC, no GPU) and the run-time match logic.

Only the small ``corr_lookup`` module is built (a few seconds for sm_90); the tile modules take
minutes and are built by hand (README, "Kernels built ahead of time").
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

wp = pytest.importorskip("warp")

from twins_rt import cli  # noqa: E402
from twins_rt.ops import _aot  # noqa: E402
from twins_rt.ops import _warp_modules as wm  # noqa: E402
from twins_rt.ops import _warp_runtime as rt  # noqa: E402


@dataclass(frozen=True)
class FakeDevice:
    """What the match logic reads of a ``wp.Device``: a simulated CUDA device."""

    arch: int
    ordinal: int = 0

    def __str__(self) -> str:
        return f"cuda:{self.ordinal}"


def _nvrtc_or_skip() -> None:
    try:
        _aot.nvrtc_archs()
    except _aot.NvrtcUnavailable as exc:
        pytest.skip(f"no NVRTC here: {exc}")


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    _nvrtc_or_skip()
    out = tmp_path_factory.mktemp("aot") / "bundle-sm90"
    assert cli.main(["build-kernels", "--arch", "90", "--modules", "corr_lookup", "--out", str(out)]) == 0
    return out


@pytest.fixture
def use_bundles(monkeypatch):
    """Point TWINS_RT_KERNEL_BUNDLE at the given folders (manifest cache cleared)."""

    def use(*dirs: Path) -> None:
        monkeypatch.setenv(_aot.BUNDLE_ENV, ":".join(str(d) for d in dirs))
        _aot._read_bundle.cache_clear()

    yield use
    _aot._read_bundle.cache_clear()


def _lookup_module():
    return wp.get_module(rt.kernels("corr_lookup").__name__)


def _edited_copy(src: Path, dst: Path, **changes) -> Path:
    shutil.copytree(src, dst)
    m = json.loads((dst / _aot.MANIFEST).read_text())
    for key, value in changes.items():
        if key in ("hash", "block_dim"):
            m["modules"]["corr_lookup"][key] = value
        else:
            m[key] = value
    (dst / _aot.MANIFEST).write_text(json.dumps(m))
    return dst


def test_manifest(bundle: Path) -> None:
    m = _aot.Manifest.from_json((bundle / _aot.MANIFEST).read_text())
    assert m.format == _aot.FORMAT and m.warp_version == wp.config.version
    assert m.archs == (90,) and m.mathdx is False
    assert list(m.modules) == ["corr_lookup"] and "common" in m.skipped
    rec = m.modules["corr_lookup"]
    mod = _lookup_module()
    assert rec.block_dim == rt.module_block_dim("corr_lookup") == 256
    assert rec.hash == mod.get_module_hash(rec.block_dim).hex()
    assert rec.options["block_dim"] == 256 and rec.options["enable_mathdx_gemm"] is False
    assert rec.kernels == 4 * 3  # 4 generic kernels x 3 dtype pairs
    assert rec.binaries == {"sm90": f"{mod.get_module_identifier(256)}.sm90.cubin"}
    on_disk = {p.name: p.stat().st_size for p in (bundle / "corr_lookup").iterdir()}
    assert rec.files == on_disk and rec.files[rec.binaries["sm90"]] > 10_000
    assert m.total_bytes == sum(on_disk.values())
    assert rec.build_s["sm90"] > 0 and m.build_s >= rec.build_s["sm90"]


def test_match_picks_bundle_for_sm90(bundle: Path, use_bundles) -> None:
    use_bundles(bundle)
    found = _aot.find_bundle(_lookup_module(), FakeDevice(90))
    assert found is not None and found.path == bundle


@pytest.mark.parametrize("case", ["arch", "hash", "warp", "mathdx", "malformed", "missing-cubin"])
def test_mismatch_is_ignored_with_one_debug_line(bundle: Path, use_bundles, tmp_path, caplog, case) -> None:
    arch = 90
    if case == "arch":
        target, arch = bundle, 86
    elif case == "hash":
        target = _edited_copy(bundle, tmp_path / "b", hash="0" * 64)
    elif case == "warp":
        target = _edited_copy(bundle, tmp_path / "b", warp_version="1.18.0")
    elif case == "mathdx":
        target = _edited_copy(bundle, tmp_path / "b", mathdx=True)
    elif case == "malformed":
        target = tmp_path / "b"
        target.mkdir()
        (target / _aot.MANIFEST).write_text("{not json")
    else:
        target = _edited_copy(bundle, tmp_path / "b")
        for cubin in (target / "corr_lookup").glob("*.cubin"):
            cubin.unlink()
    use_bundles(target)
    with caplog.at_level(logging.DEBUG, logger=_aot.__name__):
        assert _aot.find_bundle(_lookup_module(), FakeDevice(arch)) is None
        assert _aot.load_from_bundle(_lookup_module(), FakeDevice(arch)) is None  # never raises
    lines = [r.getMessage() for r in caplog.records if r.name == _aot.__name__]
    # one line per lookup; an unreadable manifest is read (and reported) once per process
    assert len(lines) == (1 if case == "malformed" else 2) and len(set(lines)) == 1, lines
    expect = {"arch": "no sm_86 build", "hash": "module hash", "warp": "Warp 1.18.0", "mathdx": "mathdx on",
              "malformed": "cannot read", "missing-cubin": "is missing"}[case]
    assert expect in lines[0] and str(target) in lines[0]


def test_first_matching_bundle_wins(bundle: Path, use_bundles, tmp_path) -> None:
    stale = _edited_copy(bundle, tmp_path / "stale", hash="f" * 64)
    use_bundles(stale, bundle)
    found = _aot.find_bundle(_lookup_module(), FakeDevice(90))
    assert found is not None and found.path == bundle


def test_bundle_locations(monkeypatch, tmp_path, bundle: Path) -> None:
    monkeypatch.setenv(_aot.BUNDLE_ENV, "off")
    assert _aot.bundle_dirs() == []
    monkeypatch.delenv(_aot.BUNDLE_ENV)
    root = tmp_path / ".device"
    shutil.copytree(bundle, root / "kernel-bundle-sm90")
    (root / "kernel-bundle-empty").mkdir()  # no manifest: not a bundle
    monkeypatch.setattr(_aot, "default_bundle_root", lambda: root)
    assert _aot.bundle_dirs() == [root / "kernel-bundle-sm90"]
    assert _aot.default_bundle_dir((80, 90), True).name == "kernel-bundle-sm80-sm90-mathdx"


def test_block_dim_fixed_per_module() -> None:
    for name in ("corr_lookup", "corr_lookup_fused", "pairwise_sqdiff", "corr_volume", "linear_attention"):
        assert wp.get_module(rt.kernels(name).__name__).options["block_dim"] == rt.module_block_dim(name)
    assert rt.module_block_dim("corr_volume") == rt.module_block_dim("linear_attention") == rt.tile_block_dim()
    assert rt.module_block_dim("corr_lookup") == 256


def test_every_generic_kernel_declares_its_overloads() -> None:
    """Ahead-of-time builds skip a generic kernel without overloads (Warp only warns) while the
    CPU backend compiles it at its first launch: such a kernel passes every CPU test and is
    missing from the bundle a GPU runs. Every generic kernel of every kernel module declares
    overloads."""
    from twins_rt._kernel_loader import warp_module
    from twins_rt.ops._aot import kernel_module_names

    bare = {}
    for name, why in kernel_module_names().items():
        if why is not None:
            continue
        mod = wp.get_module(warp_module(name).__name__)
        bare[name] = sorted(k.key for k in mod.kernels.values() if k.is_generic and not k.overloads)
    assert len(bare) >= 8 and not any(bare.values()), bare


def test_launches_use_the_built_overloads() -> None:
    """A launch whose argument types matched no declared overload would add one, change the
    module hash and miss the bundle: run the lookup op (forward and backward) and check that
    nothing moved."""
    from twins_rt import verify

    mod = _lookup_module()
    before = mod.get_module_hash(256).hex()
    counts = {k: len(v.overloads) for k, v in mod.kernels.items()}
    gen = torch.Generator().manual_seed(0)
    for case in [c for c in verify.cases() if c.op == "corr_lookup"][:2]:
        for dtype in (torch.float32, torch.float64):  # the CPU backend has no float16
            x = {n: t.requires_grad_(n in case.differentiable) for n, t in case.build(gen, torch.device("cpu"), dtype).items()}
            out = case.call(x, "warp")
            out.sum().backward()
    assert {k: len(v.overloads) for k, v in mod.kernels.items()} == counts
    assert mod.get_module_hash(256).hex() == before


def test_every_kernel_choice_launches_declared_overloads(monkeypatch) -> None:
    """Every op's table, forward and backward, in float32 and float64, under every value of every
    named kernel switch: no launch adds an overload to any kernel module (one would change the module's
    hash and miss the bundle a GPU runs, which compiles nothing)."""
    from twins_rt import kernel_config as kc
    from twins_rt import verify
    from twins_rt._kernel_loader import warp_module
    from twins_rt.kernel_config import kernel_config
    from twins_rt.ops._aot import kernel_module_names

    mods = {n: wp.get_module(warp_module(n).__name__) for n, why in kernel_module_names().items() if why is None}

    def counts():
        return {n: {k: len(v.overloads) for k, v in m.kernels.items()} for n, m in mods.items()}

    before = counts()
    # the defaults, then every other value of every named kernel switch, one at a time
    choices = [{}, *({name: c} for name, sw in kc.SWITCHES.items() for c in sw.choices if c != sw.default)]
    assert {"stereo_forward": "window"} in choices and {"deform_forward": "split4x4"} in choices
    gen = torch.Generator().manual_seed(0)
    cases = [c for c in verify.cases() if "warp" in verify.backends_for(c.op)]
    for choice in choices:
        with kernel_config(**choice):
            for case in cases:
                for dtype in (torch.float32, torch.float64):
                    x = {n: t.requires_grad_(n in case.differentiable)
                         for n, t in case.build(gen, torch.device("cpu"), dtype).items()}
                    out = case.call(x, "warp")
                    if case.differentiable:
                        out.sum().backward()
    assert counts() == before


@pytest.mark.parametrize("argv, expect", [
    (["--arch", "9x"], "--arch: expected comma-separated CUDA architectures such as 80,86,89,90, got '9x'"),
    (["--arch", ""], "--arch: expected"),
    (["--arch", "91"], "got 91"),
    (["--arch", "90", "--modules", "nope"], "--modules: expected names from"),
    (["--arch", "90", "--modules", "common"], "'common' has no Warp kernels"),
])
def test_cli_bad_arguments_exit_2(argv, expect, capsys) -> None:
    if argv[1] == "91":
        _nvrtc_or_skip()
    assert cli.main(["build-kernels", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("twins-rt build-kernels: error: ") and expect in err[0], err


def test_cli_out_must_be_a_bundle_folder(tmp_path, capsys) -> None:
    _nvrtc_or_skip()
    (tmp_path / "notes.txt").write_text("x")
    assert cli.main(["build-kernels", "--arch", "90", "--modules", "corr_lookup", "--out", str(tmp_path)]) == 2
    assert "--out: expected" in capsys.readouterr().err


def test_parse_archs() -> None:
    assert _aot.parse_archs("80, 86,sm_90,sm89,90") == (80, 86, 90, 89)


def test_rebuild_keeps_other_modules(bundle: Path, tmp_path) -> None:
    """Rebuilding one module into an earlier bundle keeps the others' records; the module is
    named by its old name (``lookup``), an alias of ``corr_lookup``."""
    target = tmp_path / "b"
    shutil.copytree(bundle, target)
    m = json.loads((target / _aot.MANIFEST).read_text())
    m["modules"]["other"] = dict(m["modules"]["corr_lookup"], name="other")
    (target / _aot.MANIFEST).write_text(json.dumps(m))
    (target / "other").mkdir()
    (target / "corr_lookup" / "stale.txt").write_text("x")
    assert cli.main(["build-kernels", "--arch", "90", "--modules", "lookup", "--out", str(target)]) == 0
    new = _aot.Manifest.from_json((target / _aot.MANIFEST).read_text())
    assert set(new.modules) == {"corr_lookup", "other"} and not (target / "corr_lookup" / "stale.txt").exists()


def test_kernel_resources_of_a_built_bundle(bundle: Path, tmp_path: Path) -> None:
    """benchmarks/kernel_resources.py reads registers, local-memory frame and shared memory of
    every kernel in the bundle's sm_90 cubin, and each kernel's overload from the .cu."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        import kernel_resources as kr
    finally:
        sys.path.pop(0)
    rows = kr.bundle_resources(bundle)
    m = _aot.Manifest.from_json((bundle / _aot.MANIFEST).read_text())
    cu = next((bundle / "corr_lookup").glob("*.cu")).read_text()
    assert len(rows) == cu.count('extern "C" __global__ void') > 0
    assert {r.module for r in rows} == {"corr_lookup"} and all(r.block == m.modules["corr_lookup"].block_dim for r in rows)
    for r in rows:
        assert 0 < r.registers <= 255 and r.frame_bytes >= 0 and 0 < r.occupancy <= 1, r
        assert r.overload in ("float32", "float64", "float16+float32"), r
    assert {r.kernel.split(" ")[0] for r in rows} >= {"stereo_fwd", "stereo_bwd", "flow_fwd", "flow_bwd"}
    assert kr.main([str(bundle), "--out", str(tmp_path)]) == 0
    md = (tmp_path / "kernel-resources.md").read_text()
    assert md.count("| corr_lookup |") == len(rows)
    with pytest.raises(ValueError, match="not a 64-bit little-endian ELF"):
        kr.read_cubin(b"not an elf file at all")


def test_check_block_size_hint(bundle: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    """A bundle whose only mismatch is a tile module's block size: ``--check`` names
    TWINS_RT_TILE_BLOCK_DIM with the size it was built at instead of asking for a rebuild; a
    plain module's block size (fixed at 256) or a size the variable cannot select still
    needs a rebuild. ``corr_lookup`` stands in for a tile module (building one takes minutes)."""
    built_256 = _edited_copy(bundle, tmp_path / "b256")  # corr_lookup's real block size is 256
    rt.kernels("corr_lookup")  # its module options fixed (256) before the patches below
    monkeypatch.setattr(wm, "TILED_MODULES", frozenset({"corr_lookup"}))  # launches now use the tile block size
    monkeypatch.setattr(wm, "tile_block_dim", lambda: 128)
    assert cli.main(["build-kernels", "--check", str(built_256)]) == 1
    out = capsys.readouterr().out
    assert "STALE: block_dim 256, launches use 128" in out
    assert "note: corr_lookup were built at block_dim 256: check (and run) with TWINS_RT_TILE_BLOCK_DIM=256" in out
    assert "differ only in block size" in out and "rebuild it" not in out
    both = _edited_copy(bundle, tmp_path / "b256-stale", hash="0" * 64)  # block size AND source differ
    assert cli.main(["build-kernels", "--check", str(both)]) == 1
    out = capsys.readouterr().out
    assert "STALE: block_dim 256, launches use 128" in out and "note:" not in out and "rebuild it" in out
    odd = _edited_copy(bundle, tmp_path / "b64", block_dim=64)  # not a size the variable selects
    assert cli.main(["build-kernels", "--check", str(odd)]) == 1
    out = capsys.readouterr().out
    assert "STALE: block_dim 64" in out and "note:" not in out and "rebuild it" in out
    monkeypatch.setattr(wm, "TILED_MODULES", frozenset())  # a plain module: its 256 is fixed
    plain = _edited_copy(bundle, tmp_path / "b128", block_dim=128)
    assert cli.main(["build-kernels", "--check", str(plain)]) == 1
    out = capsys.readouterr().out
    assert "STALE: block_dim 128, launches use 256" in out and "note:" not in out and "rebuild it" in out


def test_check_says_whether_a_bundle_still_matches(bundle: Path, tmp_path: Path, capsys) -> None:
    """``build-kernels --check``: a fresh bundle matches (exit 0); one whose recorded hash no
    longer matches the source is named stale with the reason (exit 1); no manifest: exit 2."""
    assert cli.main(["build-kernels", "--check", str(bundle)]) == 0  # the bundle's own arch (sm_90)
    out = capsys.readouterr().out
    assert "bundle" in out and "for sm_90: all 1 match" in out
    assert "sm_90 corr_lookup_fused" in out and "not in the bundle" in out  # the modules it does not hold are named
    stale = _edited_copy(bundle, tmp_path / "stale", hash="0" * 64)
    assert cli.main(["build-kernels", "--check", str(stale)]) == 1
    out = capsys.readouterr().out
    assert f"sm_90 {'corr_lookup':<27} STALE: module hash 000000000000" in out and "rebuild it" in out
    renamed = _edited_copy(bundle, tmp_path / "renamed")  # a bundle from before the modules were named by op
    m = json.loads((renamed / _aot.MANIFEST).read_text())
    m["modules"]["lookup"] = dict(m["modules"].pop("corr_lookup"), name="lookup")
    (renamed / _aot.MANIFEST).write_text(json.dumps(m))
    assert cli.main(["build-kernels", "--check", str(renamed)]) == 1
    assert "no kernels/warp/lookup.py in this checkout (now corr_lookup: rebuild the bundle)" in capsys.readouterr().out
    assert cli.main(["build-kernels", "--arch", "80", "--check", str(bundle)]) == 1
    assert "no sm_80 build" in capsys.readouterr().out
    # the mathdx flag is the bundle's for the check and this process's again afterwards
    before = wp.config.enable_mathdx_gemm
    lookup_hash = _lookup_module().get_module_hash(rt.module_block_dim("corr_lookup")).hex()
    mathdx = _edited_copy(bundle, tmp_path / "mathdx", mathdx=True)
    assert cli.main(["build-kernels", "--check", str(mathdx)]) == 1  # built without it: the hash differs
    assert "STALE: module hash" in capsys.readouterr().out
    assert wp.config.enable_mathdx_gemm == before
    assert _lookup_module().get_module_hash(rt.module_block_dim("corr_lookup")).hex() == lookup_hash
    assert cli.main(["build-kernels", "--check", str(tmp_path)]) == 2
    assert "readable manifest.json" in capsys.readouterr().err
