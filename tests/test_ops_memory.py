"""The fused paths never allocate the volume / the P*D channels: peak memory on the CPU.

Each measurement runs in a fresh Python process (freed memory of an earlier run must not
hide or inflate a later one): the op is warmed up on a tiny input (kernel build, runtime
set-up), then the peak resident set (VmHWM, reset through /proc/self/clear_refs) is read
around forward + backward of the real input.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import json, sys, torch
    torch.set_num_threads(1)
    from twins_rt import ops
    def status(key):
        for line in open('/proc/self/status'):
            if line.startswith(key):
                return int(line.split()[1]) * 1024
    op, backend, shape = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    def inputs(scale):
        g = torch.Generator().manual_seed(0)
        if op == 'pairwise_sqdiff_linear':
            k, b, d, h, w, o = shape
            h, w = max(2, h // scale), max(2, w // scale)
            p = k * (k - 1) // 2
            return dict(preds=torch.randn(k, b, d, h, w, generator=g), weight=torch.randn(o, p * d, generator=g),
                        bias=torch.randn(o, generator=g))
        mode, b, c, h, w = shape
        h, w = max(4, h // scale), max(4, w // scale)
        return dict(f1=torch.randn(b, c, h, w, generator=g), f2=torch.randn(b, c, h, w, generator=g),
                    coords=torch.rand(b, 1 if mode == 'stereo' else 2, h, w, generator=g) * w)
    def run(x):
        leaves = {k: v.requires_grad_(k != 'coords') for k, v in x.items()}
        if op == 'pairwise_sqdiff_linear':
            fn = ops.REFERENCES[op] if backend == 'reference' else ops.pairwise_sqdiff_linear
            kw = {} if backend == 'reference' else dict(backend=backend)
            out = fn(leaves['preds'], leaves['weight'], leaves['bias'], **kw)
        else:
            fn = ops.REFERENCES[op] if backend == 'reference' else ops.corr_lookup_fused
            kw = {} if backend == 'reference' else dict(backend=backend)
            out = fn(leaves['f1'], leaves['f2'], leaves['coords'], 3, 4, mode=shape[0], **kw)
        out.sum().backward()
        return out
    run(inputs(8))                      # warm-up: kernel builds, runtime set-up
    x = inputs(1)
    base = status('VmRSS:')
    open('/proc/self/clear_refs', 'w').write('5')
    out = run(x)
    print(json.dumps(dict(peak=status('VmHWM:') - base, out=out.numel() * out.element_size())))
""")


@functools.cache  # the reference's peak is the same for both backends' cases: measured once
def _peak_bytes(op: str, backend: str, shape: str) -> dict:
    return peak_bytes(op, backend, json.loads(shape))


def peak_bytes(op: str, backend: str, shape: list) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("TWINS_RT_BACKEND", None)
    proc = subprocess.run([sys.executable, "-c", SCRIPT, op, backend, json.dumps(shape)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


needs_clear_refs = pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(),
                                      reason="peak-RSS reset needs Linux /proc/self/clear_refs")

# (op, shape, the materialised intermediate in bytes)
CASES = [
    # volume 50 MB: at 12.6 MB (W = 256) the fused OpenCL peak (1.3 MB of output, the rest the
    # PoCL runtime's resident memory) once passed half the volume, by 2 %, on a loaded machine
    ("corr_lookup_fused", ["stereo", 1, 8, 48, 512], 48 * 512 * 512 * 4),
    ("corr_lookup_fused", ["flow", 1, 8, 40, 64], (40 * 64) ** 2 * 4),          # volume 26 MB
    ("pairwise_sqdiff_linear", [22, 1, 1, 96, 128, 8], 231 * 96 * 128 * 4),   # P*D channels 11.4 MB
]


@needs_clear_refs
@pytest.mark.parametrize("backend", ["warp", "opencl"])
@pytest.mark.parametrize("op,shape,intermediate", CASES, ids=[f"{c[0]}-{c[1][0]}" for c in CASES])
def test_fused_peak_memory_stays_below_the_intermediate(op, shape, intermediate, backend):
    ref = _peak_bytes(op, "reference", json.dumps(shape))
    fused = peak_bytes(op, backend, shape)
    # The reference really allocates the intermediate (else this test proves nothing) ...
    assert ref["peak"] > intermediate, ref
    # ... and the fused path stays far below it: inputs, output, gradients and slack only.
    assert fused["peak"] < intermediate / 2, (fused, intermediate)
    assert fused["peak"] < ref["peak"] / 4, (fused, ref)


# ------------------------------------------------- benchmarks/op_memory.py (allocation peaks)
def _op_memory():
    from _bench import load_benchmark

    return load_benchmark("op_memory")


def test_op_memory_peak_is_the_running_sum_of_allocations():
    """4 MiB + 1 MiB live, the 4 MiB freed, 2 MiB more: the peak is 5 MiB above the start,
    whatever was allocated before the call."""
    om = _op_memory()
    before = torch.empty(1 << 22)  # allocated before the call: not counted

    def fn():
        a, b = torch.empty(1 << 20), torch.empty(1 << 18)
        del a
        c = torch.empty(1 << 19)
        return b, c

    assert om.peak_bytes(fn) == (4 << 20) + (1 << 20)
    assert before.numel() == 1 << 22


def test_op_memory_report(tmp_path):
    """The script at 4x smaller shapes: every row measured, the reference's ratio 1, the Warp
    stereo and pairwise forward under their targets (no volume, no P*D channels), and the
    table names each target and result."""
    om = _op_memory()
    assert om.main(["--small", "--backends", "warp", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "op_memory.json").read_text())["rows"]
    assert {(r["op"], r["variant"]) for r in rows} == {(op, v) for op in om.TARGETS for v in ("reference", "warp")}
    peak = {(r["op"], r["variant"]): r["peak_fwd_mb"] for r in rows}
    assert all(v and v > 0 for v in peak.values()), peak
    for op in ("corr_lookup_fused/stereo", "pairwise_sqdiff_linear"):
        assert peak[op, "warp"] / peak[op, "reference"] <= om.TARGETS[op], peak
    md = (tmp_path / "op_memory.md").read_text()
    assert md.count("| met |") >= 2 and "<= 0.25" in md


def test_op_memory_rejects_opencl(tmp_path, capsys):
    with pytest.raises(SystemExit):
        _op_memory().main(["--backends", "opencl", "--out", str(tmp_path)])
    assert "--backends: expected names from" in capsys.readouterr().err
