"""Cold start of each Warp kernel module: process start -> first output of one op call.

For every module (``corr_lookup``, ``corr_lookup_fused``, ``pairwise_sqdiff``, ``linear_attention``,
``corr_volume``; the old names ``lookup``, ``fused``, ``pairwise``, ``gemm`` are aliases) and
mode, a fresh Python process imports twins_rt and calls one op through the Warp backend
(forward, float32, the first shape of ``twins_rt.verify``), synchronises, and reports. The
parent times from just before spawning the process to the child's result line.

- ``jit``: ``TWINS_RT_KERNEL_BUNDLE=off``: Warp compiles the module (NVRTC on CUDA, LLVM on
  the CPU) into an EMPTY Warp kernel cache (``WARP_CACHE_PATH`` = a new temporary folder),
  as on a fresh GPU lease.
- ``bundle``: ``TWINS_RT_KERNEL_BUNDLE=<--bundle>`` and an empty Warp cache as well: the
  module comes from the bundle's cubin (``loaded_from_bundle``) and nothing is compiled
  (``cache_binaries`` counts the binaries Warp wrote to its cache: 0 expected on CUDA).
  On the CPU there are no cubins, so both modes compile: the CPU run only checks the tool.

``--warp-cache shared`` uses the normal Warp cache instead (a warm-cache measurement).

    python benchmarks/cold_start.py --device cuda --bundle .device/kernel-bundle-sm90 \\
        --out benchmarks/results/cold_start.json
    python benchmarks/cold_start.py --device cpu --modules corr_lookup,pairwise_sqdiff
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OPS = {"corr_lookup": "corr_lookup", "corr_lookup_fused": "corr_lookup_fused", "pairwise_sqdiff": "pairwise_sqdiff",
       "linear_attention": "linear_attention", "corr_volume": "corr_volume"}  # kernel module -> the op it serves
RESULT = "COLD_START_RESULT "


def child(module: str, device: str) -> int:
    """Runs inside the measured process."""
    t0 = time.perf_counter()
    import torch

    from twins_rt import verify
    from twins_rt.ops import _aot

    t_import = time.perf_counter() - t0
    dev = torch.device(device)
    case = next(c for c in verify.cases() if c.op == OPS[module])
    x = case.build(torch.Generator().manual_seed(0), dev, torch.float32)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t1 = time.perf_counter()
    out = case.call(x, "warp")
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t_call = time.perf_counter() - t1
    first_output_epoch = time.time()
    t2 = time.perf_counter()
    case.call(x, "warp")
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t_second = time.perf_counter() - t2
    cache = Path(os.environ.get("WARP_CACHE_PATH", "")) if os.environ.get("WARP_CACHE_PATH") else None
    binaries = (sum(1 for p in cache.rglob("*") if p.suffix in (".cubin", ".ptx", ".o")) if cache else None)
    loaded = {k[0].rsplit(".", 1)[-1]: str(v) for k, v in _aot.LOADED.items()}
    print(RESULT + json.dumps({
        "op": case.op, "case": case.id, "output_shape": list(out.shape), "import_s": round(t_import, 4),
        "first_output_epoch": first_output_epoch, "first_call_s": round(t_call, 4), "second_call_s": round(t_second, 6),
        "loaded_from_bundle": module in loaded, "bundle_loads": loaded, "cache_binaries": binaries,
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
    }), flush=True)
    return 0


def measure(module: str, mode: str, *, device: str, bundle: Path | None, shared_cache: bool,
            timeout_s: float) -> dict:
    env = dict(os.environ)
    env["TWINS_RT_KERNEL_BUNDLE"] = str(bundle) if mode == "bundle" and bundle else "off"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    with tempfile.TemporaryDirectory(prefix="warp-cache-") as cache:
        if not shared_cache:
            env["WARP_CACHE_PATH"] = cache
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", module, "--device", device]
        t0 = time.perf_counter()
        spawn_epoch = time.time()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        row: dict = {"module": module, "mode": mode}
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
            row.update(rc=None, error=f"timed out after {timeout_s:.0f} s")
            return row
        row["process_s"] = round(time.perf_counter() - t0, 4)  # spawn -> exit (includes a second call)
        row["rc"] = proc.returncode
        lines = [ln for ln in out.splitlines() if ln.startswith(RESULT)]
        if proc.returncode != 0 or not lines:
            row["error"] = (err.strip().splitlines() or ["no output"])[-1]
            return row
        row.update(json.loads(lines[-1][len(RESULT):]))
        # process start -> first output, on one clock (same machine)
        row["wall_s"] = round(row.pop("first_output_epoch") - spawn_epoch, 4)
        return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu")
    p.add_argument("--bundle", type=Path, default=None,
                   help="kernel bundle folder for the 'bundle' mode (default: none, only 'jit' runs)")
    p.add_argument("--modules", default=",".join(OPS), help=f"comma-separated, default {','.join(OPS)}")
    p.add_argument("--modes", default="jit,bundle", help="jit,bundle (default both; bundle needs --bundle)")
    p.add_argument("--warp-cache", choices=("fresh", "shared"), default="fresh",
                   help="fresh: an empty Warp kernel cache per process (default); shared: the usual one")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per process (default 900)")
    p.add_argument("--out", type=Path, default=None, help="write the JSON here as well as to stdout")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        return child(a.child, a.device)
    from twins_rt._kernel_loader import WARP_MODULE_ALIASES

    modules = [WARP_MODULE_ALIASES.get(m.strip(), m.strip()) for m in a.modules.split(",") if m.strip()]
    bad = [m for m in modules if m not in OPS]
    if bad:
        p.error(f"--modules: expected names from {','.join(OPS)}, got {','.join(bad)}")
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    if any(m not in ("jit", "bundle") for m in modes):
        p.error(f"--modes: expected jit and/or bundle, got {a.modes!r}")
    if "bundle" in modes and a.bundle is None:
        modes.remove("bundle")
        print("no --bundle given: running the jit mode only", file=sys.stderr)
    if a.bundle is not None and not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle: expected a kernel bundle folder with manifest.json, got {a.bundle}")
    runs = []
    for module in modules:
        for mode in modes:
            row = measure(module, mode, device=a.device, bundle=a.bundle.resolve() if a.bundle else None,
                          shared_cache=a.warp_cache == "shared", timeout_s=a.timeout)
            runs.append(row)
            print(f"{module:17s} {mode:6s} " + (f"{row['wall_s']:8.2f} s to first output "
                  f"(first call {row['first_call_s']:.2f} s, bundle {row['loaded_from_bundle']})"
                  if "wall_s" in row else f"FAILED: {row.get('error')}"), file=sys.stderr, flush=True)
    summary = {}
    for module in modules:
        by = {r["mode"]: r.get("wall_s") for r in runs if r["module"] == module}
        if by.get("jit") is not None and by.get("bundle") is not None:
            by["saved_s"] = round(by["jit"] - by["bundle"], 4)
        summary[module] = by
    manifest = json.loads((a.bundle / "manifest.json").read_text()) if a.bundle else None
    result = {
        "device": a.device, "warp_cache": a.warp_cache,
        "device_name": next((r.get("device_name") for r in runs if r.get("device_name")), None),
        "bundle": str(a.bundle) if a.bundle else None,
        "bundle_archs": manifest["archs"] if manifest else None,
        "bundle_mathdx": manifest["mathdx"] if manifest else None,
        "bundle_warp": manifest["warp_version"] if manifest else None,
        "mathdx_env": os.environ.get("TWINS_RT_WARP_MATHDX", "0"),
        "runs": runs, "summary": summary,
    }
    text = json.dumps(result, indent=1)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")
    return 0 if all("wall_s" in r for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
