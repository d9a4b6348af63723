"""Declarative ops: one ``OpSpec`` per op folder, and every central table a view of the specs.

The toy op is the one ``docs/adding-an-op.md`` walks through: its code blocks are written into
a temporary op folder, found by ``twins_rt.ops`` like any other, checked in every view, and
removed again.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import re
import sys
from pathlib import Path

import pytest
import torch

from twins_rt import ops, verify
from twins_rt.deploy import tune
from twins_rt.ops import _registry, _spec, _wiring

from _bench import load_benchmark

DOC = Path(__file__).resolve().parents[1] / "docs" / "adding-an-op.md"
TOY = "toy_scale"


def _doc_files() -> dict[str, str]:
    """``{relative path: source}`` of the walk-through's ``<!-- file: ... -->`` code blocks."""
    blocks = re.findall(r"<!-- file: (\S+) -->\n```python\n(.*?)```", DOC.read_text(), flags=re.S)
    return dict(blocks)


def _views() -> dict[str, bool]:
    """Whether the toy shows in each view."""
    return {
        "OPS": TOY in ops.OPS,
        "REFERENCES": TOY in ops.REFERENCES,
        "FAKE_OUTPUTS": TOY in _wiring.FAKE_OUTPUTS,
        "custom op": TOY in _wiring._OPS,
        "torch.ops": hasattr(torch.ops.twins_rt, TOY),
        "auto priority": TOY in _registry._AUTO_PRIORITY.get("cuda", {}),
        "verify cases": any(c.op == TOY for c in verify.cases()),
        "gradcheck cases": any(c.op == TOY for c in verify.cases("gradcheck")),
        "tune": TOY in tune.OPS_IN_MODEL,
        "export": hasattr(ops, TOY),
        "bench cases": any(c.op == TOY for c in _spec.bench_cases()),
        "bench_ops": any(c.op == TOY for c in _BENCH["bench_ops"].cases()),
        "op_memory": any(op == TOY for op, _, _ in _BENCH["op_memory"].cases(small=True)),
        "ncu_ops": any(n.startswith(f"{TOY}-") for n in _BENCH["ncu_ops"].case_names()),
    }


_BENCH = {name: load_benchmark(name) for name in ("bench_ops", "op_memory", "ncu_ops")}


@contextlib.contextmanager
def _toy_op_folder(root: Path, monkeypatch: pytest.MonkeyPatch):
    """The walk-through's folder under ``root``, on ``twins_rt.ops``' path and imported the way
    the package imports op folders; afterwards unregistered, unexported and unimported."""
    files = _doc_files()
    assert set(files) == {f"{TOY}/__init__.py", f"{TOY}/reference.py", f"{TOY}/torch.py", f"{TOY}/warp.py"}
    for rel, source in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(source)
    monkeypatch.setattr(ops, "__path__", [*ops.__path__, str(root)])
    monkeypatch.setattr(ops, "__all__", list(ops.__all__))
    try:
        assert ops._import_op_folders() == [TOY]
        yield sys.modules[f"twins_rt.ops.{TOY}"]
    finally:
        if TOY in ops.OPS:
            _spec.unregister(TOY)
        for name in [m for m in sys.modules if m == f"twins_rt.ops.{TOY}" or m.startswith(f"twins_rt.ops.{TOY}.")]:
            del sys.modules[name]
        if hasattr(ops, TOY):
            delattr(ops, TOY)


def test_contract_ops_are_the_registered_specs_in_order():
    names = ("corr_volume", "corr_lookup", "corr_lookup_fused", "linear_attention", "pairwise_sqdiff",
             "pairwise_sqdiff_linear")
    # the contract's ops first, in its order, then the runtime's own (decisions D-53, D-51: torch and warp)
    own = ("depthwise_conv2d", "ms_deform_attn")
    assert ops.OPS == names + own and repr(ops.OPS) == repr(names + own)
    assert list(ops.REFERENCES) == list(names + own)
    for name in own:
        assert [b for b in ops.BACKENDS if ops.BACKENDS[b].implements(name)] == ["torch", "warp"]
    for name in names:
        spec = _spec.get(name)
        assert spec.function is getattr(ops, name) and spec.reference is ops.REFERENCES[name]
        assert _wiring.FAKE_OUTPUTS[name] is spec.fake
        assert spec.package == f"twins_rt.ops.{name}"
        # every backend, torch included, has a module in the op's folder
        assert [b for b in ops.BACKENDS if ops.BACKENDS[b].implements(name)] == ["torch", "warp", "opencl"]
    assert tune.OPS_IN_MODEL == ("corr_lookup_fused", "corr_volume", "corr_lookup", "linear_attention",
                                 "pairwise_sqdiff_linear", "ms_deform_attn", "depthwise_conv2d")
    assert verify.backends_for("ms_deform_attn") == verify.backends_for("depthwise_conv2d") == ["warp"]
    assert [verify.backends_for(n) for n in names] == [["warp", "opencl"]] * 2 + [["torch", "warp", "opencl"]] + \
        [["warp", "opencl"]] * 3


def test_the_spec_module_imports_no_op():
    """The registration arrow runs from each op folder to ``_spec``, never back."""
    tree = ast.parse(Path(_spec.__file__).read_text())
    imported = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in imported if m and m.startswith("twins_rt")], imported


def test_reference_modules_hold_ground_truth_only():
    """``reference.py`` defines the op's reference and the checks it makes, nothing that
    launches or selects (those moved to the op's package and its ``torch.py``)."""
    for name in ops.OPS:
        module = sys.modules[f"twins_rt.ops.{name}.reference"]
        assert getattr(module, name) is ops.REFERENCES[name]
        assert not set(vars(module)) & {"launcher_levels", "pool_targets", "fused_lookup_torch", "check_pool_size",
                                        "AUTO_MATERIALISE_BUDGET_BYTES"}, name
    # the launchers take their input rule from the op's package, not from the reference
    for backend in ("warp", "opencl"):
        src = (Path(ops.__file__).parent / "corr_lookup_fused" / f"{backend}.py").read_text()
        assert "from twins_rt.ops.corr_lookup_fused import launcher_levels" in src, backend


def test_a_toy_op_folder_shows_in_every_view_and_leaves_none(tmp_path, monkeypatch):
    if ops.BACKENDS["warp"].unavailable_reason():
        pytest.skip(ops.BACKENDS["warp"].unavailable_reason())
    assert not any(_views().values())
    with _toy_op_folder(tmp_path, monkeypatch) as toy:
        assert all(_views().values()), _views()
        assert ops.OPS[-1] == TOY and TOY in ops.__all__ and ops.toy_scale is toy.toy_scale
        assert tune.OPS_IN_MODEL[-1] == TOY  # tune_rank 99: searched last
        assert _registry._AUTO_PRIORITY["cuda"][TOY] == ("warp", "torch")
        assert [c.id for c in verify.cases() if c.op == TOY] == ["N5", "N17"]
        # its bench case: in the view (quick too), a bench_ops group of its own, every script's list
        assert [c.name for c in _spec.bench_cases(TOY, quick=True)] == ["N1M"]
        assert _BENCH["bench_ops"].groups()[TOY] == (TOY,)
        assert f"{TOY}-N1M" in _BENCH["ncu_ops"].case_names() and _BENCH["op_memory"].targets()[TOY] is None
        x1m = _spec.bench_case(TOY, "N1M").build("cpu")
        assert x1m.leaves == x1m.args and torch.equal(ops.toy_scale(*x1m.args, **x1m.kwargs), 3 * x1m.args[0])
        # dispatch: auto by device, explicit backends, and a backend without a module
        x = torch.arange(4.0, requires_grad=True)
        assert ops.select_backend(TOY, None, torch.device("cpu"), torch.float32).name == "torch"
        assert ops.select_backend(TOY, None, torch.device("cuda"), torch.float32).name == "warp"
        for backend in ("torch", "warp"):
            out = ops.toy_scale(x, scale=3.0, backend=backend)
            (g,) = torch.autograd.grad(out.sum(), [x])
            assert torch.equal(out, 3 * x.detach()) and torch.equal(g, torch.full((4,), 3.0))
        assert not ops.BACKENDS["opencl"].implements(TOY)
        with pytest.raises(ops.BackendError, match="does not implement toy_scale"):
            ops.toy_scale(x, backend="opencl")
        # verify: warp is checked (torch is the reference), and passes in the check matrix
        assert verify.backends_for(TOY) == ["warp"]
        rows = verify.run_matrix(devices=["cpu"], ops_filter=[TOY], progress=False)
        assert [(r.backend, r.dtype, r.cases, r.passed) for r in rows] == [("warp", "float32", 2, True),
                                                                          ("warp", "float64", 2, True)]
        # the custom op: fake, autograd and AOT dispatch, with the arguments dispatch passes
        (case,) = verify.cases("gradcheck")[-1:]
        inputs = case.build(torch.Generator().manual_seed(0), torch.device("cpu"), torch.float64)
        torch.library.opcheck(torch.ops.twins_rt.toy_scale.default,
                              ("warp", [inputs["x"].requires_grad_()], '{"scale": 2.0}'))
        assert _wiring.FAKE_OUTPUTS[TOY](inputs["x"], scale=2.0).shape == inputs["x"].shape
    assert not any(_views().values()), _views()
    # the name is free again: the same folder registers anew
    with _toy_op_folder(tmp_path, monkeypatch):
        assert TOY in ops.OPS
    assert TOY not in ops.OPS


def _toy_spec(**changes) -> _spec.OpSpec:
    base = _spec.get("pairwise_sqdiff")
    return dataclasses.replace(base, name="toy_refused", **changes)


def test_register_refuses_bad_specs_and_leaves_nothing_behind():
    with pytest.raises(ValueError, match="already registered"):
        _spec.register(_spec.get("corr_volume"))
    with pytest.raises(ValueError, match="unknown sizes"):
        _spec.register(_toy_spec(cases={"huge": list}))
    with pytest.raises(ValueError, match=r"auto_priority\['cuda'\] names unknown backends \['cuda'\]"):
        _spec.register(_toy_spec(auto_priority={"cuda": ("cuda", "torch")}))
    assert "toy_refused" not in ops.OPS and "toy_refused" not in _wiring._OPS
    assert not hasattr(torch.ops.twins_rt, "toy_refused")
    with pytest.raises(ValueError, match="op must be one of"):
        _spec.get("toy_refused")
