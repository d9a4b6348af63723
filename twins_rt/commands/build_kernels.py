"""``twins-rt build-kernels``: compile the Warp kernel modules ahead of time into a bundle.

See :mod:`twins_rt.ops._aot` for the bundle layout, what is built and how a GPU run finds
and checks it (``TWINS_RT_KERNEL_BUNDLE``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

NAME = "build-kernels"
HELP = "compile the Warp kernel modules for CUDA ahead of time (NVRTC, no GPU) into a kernel bundle"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arch", default=None,
                   help="comma-separated CUDA architectures (default 80,86,89,90; with --check: the bundle's own)")
    p.add_argument("--out", default=None,
                   help="bundle folder (default <checkout>/.device/kernel-bundle-sm<archs>[-mathdx])")
    p.add_argument("--modules", default=None,
                   help="comma-separated kernels/warp modules, named by op (default: every module with kernels); "
                        "the old names gemm, lookup, fused, fused_tile, pairwise, pairwise_tile still work")
    p.add_argument("--mathdx", action="store_true",
                   help="build tile_matmul with libmathdx (cuBLASDx): the bundle serves TWINS_RT_WARP_MATHDX=1 runs")
    p.add_argument("--check", default=None, metavar="BUNDLE",
                   help="build nothing: say whether each module of an existing bundle still matches this checkout "
                        "for each --arch (exit 1 when one does not; default: build)")


def run(args: argparse.Namespace) -> int:
    from twins_rt.ops import _aot

    if args.check is not None:
        return _check(Path(args.check), None if args.arch is None else _aot.parse_archs(args.arch))
    archs = _aot.parse_archs("80,86,89,90" if args.arch is None else args.arch)
    try:
        _aot.nvrtc_archs()
    except _aot.NvrtcUnavailable as exc:
        print(f"twins-rt {NAME}: error: {exc}", file=sys.stderr)
        return 1
    modules = _aot.parse_modules(args.modules)
    out = Path(args.out) if args.out else _aot.default_bundle_dir(archs, args.mathdx)
    print(f"building {','.join(modules)} for {','.join(f'sm_{a}' for a in archs)} "
          f"(mathdx {'on' if args.mathdx else 'off'}) into {out}", flush=True)
    m = _aot.build_bundle(out=out, archs=archs, modules=modules, mathdx=args.mathdx)
    for name, rec in m.modules.items():
        print(f"  {name:<27} {sum(rec.build_s.values()):8.1f} s  {sum(rec.files.values()) / 2**20:7.2f} MiB  "
              f"hash {rec.hash[:12]}  block_dim {rec.block_dim}")
    for name, why in m.skipped.items():
        print(f"  {name:<27} skipped: {why}")
    print(f"bundle {out}: {m.total_bytes / 2**20:.2f} MiB in {m.build_s:.1f} s; "
          f"use it with {_aot.BUNDLE_ENV}={out.resolve()}")
    return 0


def _check(bundle: Path, archs: tuple[int, ...] | None) -> int:
    from twins_rt.ops import _aot

    try:
        results = _aot.check_bundle(bundle, archs=archs)
    except ValueError as exc:
        print(f"twins-rt {NAME}: error: --check: {exc}", file=sys.stderr)
        return 2
    stale, rebuild = [], False
    for arch, result in results.items():
        for name, why in result.modules.items():
            print(f"  sm_{arch} {name:<27} {'matches' if why is None else 'STALE: ' + why}")
            if why is not None:
                stale.append(f"sm_{arch} {name}")
                rebuild = rebuild or name not in result.hinted
        for name in result.absent:
            print(f"  sm_{arch} {name:<27} not in the bundle: Warp compiles it on its first launch")
        if result.hint:
            print(f"  note: {result.hint}")
    n = sum(len(r.modules) for r in results.values())
    print(f"bundle {bundle} for {','.join(f'sm_{a}' for a in results)}: "
          + (f"{len(stale)} of {n} do not match ({', '.join(stale)}): "
             + ("rebuild it" if rebuild else "they differ only in block size: see the note above")
             if stale else f"all {n} match"))
    return 1 if stale else 0
