"""Per-kernel resources of a kernel bundle's cubins, read on any machine (no GPU, no CUDA toolkit).

``python3 benchmarks/kernel_resources.py BUNDLE [--out DIR]`` reads every module's cubin of a
``twins-rt build-kernels`` bundle and writes ``kernel-resources.json`` and ``.md``: for each
kernel (Warp's ``<key>_<hash>_cuda_kernel_forward|backward``, the overload named by the array
dtypes of its CUDA signature) the registers per thread, the local-memory frame per thread
(register spills and stack arrays: 0 is what a kernel at its limit wants), static and
dynamic shared memory per block, the block size the runtime launches with, and the
theoretical occupancy on the SM the cubin is for, with what limits it (threads, blocks,
registers or shared memory). ``cuobjdump --dump-resource-usage`` tells the same, where a
CUDA toolkit is installed; this reads the ELF sections itself:

- ``.nv.info``: ``EIATTR_REGCOUNT`` (0x2f) and ``EIATTR_FRAME_SIZE`` (0x11) per function symbol;
- ``.nv.shared.<kernel>``: static shared memory (a NOBITS section: its size);
- the module's ``.meta`` (Warp): ``<kernel>_smem_bytes``, the dynamic shared memory Warp
  launches a tile kernel with.

Occupancy model (CUDA occupancy calculator, compute capability 9.0, the H100 and H200): 2048
threads, 32 blocks, 64 warps, 65,536 registers in 4 sub-partitions (allocated per warp in units
of 256; a warp's registers lie in one sub-partition) and 233,472 bytes of shared memory per SM
(allocated in units of 128 bytes, 1 KiB reserved per block). The local-memory frame is what the
compiler could not keep in registers (spills) or put there (indexed stack arrays).
"""

from __future__ import annotations

import argparse
import json
import re
import struct
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

EIATTR_FRAME_SIZE = 0x11
EIATTR_REGCOUNT = 0x2F
_EIFMT_NVAL, _EIFMT_BVAL, _EIFMT_HVAL, _EIFMT_SVAL = 1, 2, 3, 4


@dataclass(frozen=True)
class SmLimits:
    """Per-SM limits of one compute capability (defaults: 9.0)."""

    threads: int = 2048
    blocks: int = 32
    warps: int = 64
    registers: int = 65536
    sub_partitions: int = 4   # the register file is split over 4 schedulers; a warp lives in one
    register_unit: int = 256  # registers are allocated per warp in units of this many
    shared_unit: int = 128    # shared memory is allocated per block in units of this many bytes
    max_registers_per_thread: int = 255
    shared_bytes: int = 233472
    shared_reserved_per_block: int = 1024


SM90 = SmLimits()


def occupancy(*, block: int, registers: int, shared_bytes: int, sm: SmLimits = SM90) -> tuple[float, int, str]:
    """``(fraction of the SM's warps, resident blocks per SM, the limiting resource)`` of a
    kernel with ``block`` threads, ``registers`` per thread and ``shared_bytes`` per block."""
    if block < 1:
        raise ValueError(f"block must be >= 1 thread, got {block}")
    if not 0 <= registers <= sm.max_registers_per_thread:
        raise ValueError(f"registers must be in 0..{sm.max_registers_per_thread}, got {registers}")
    warps = -(-block // 32)
    limits = {"threads": sm.threads // (warps * 32), "blocks": sm.blocks, "warps": sm.warps // warps}
    if registers:
        # warps that fit each sub-partition's share of the register file, times the sub-partitions
        per_warp = -(-registers * 32 // sm.register_unit) * sm.register_unit
        fit = sm.registers // sm.sub_partitions // per_warp * sm.sub_partitions
        limits["registers"] = fit // warps
    per_block_smem = -(-shared_bytes // sm.shared_unit) * sm.shared_unit + sm.shared_reserved_per_block
    limits["shared memory"] = sm.shared_bytes // per_block_smem
    limiter = min(limits, key=lambda k: limits[k])
    blocks = limits[limiter]
    return blocks * warps / sm.warps, blocks, limiter


def _sections(data: bytes) -> list[dict]:
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise ValueError("not a 64-bit little-endian ELF file (a cubin)")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    secs = []
    for i in range(shnum):
        name, typ, _flags, _addr, offset, size, link, _info, _align, _entsize = struct.unpack_from(
            "<IIQQQQIIQQ", data, shoff + i * shentsize)
        secs.append({"name": name, "type": typ, "offset": offset, "size": size, "link": link})
    strtab = secs[shstrndx]["offset"]
    for s in secs:
        s["name"] = _cstr(data, strtab + s["name"])
    return secs


def _cstr(data: bytes, at: int) -> str:
    return data[at:data.index(b"\0", at)].decode()


def _symbols(data: bytes, secs: list[dict]) -> list[str]:
    sym = next(s for s in secs if s["type"] == 2)  # SHT_SYMTAB
    names_at = secs[sym["link"]]["offset"]
    return [_cstr(data, names_at + struct.unpack_from("<I", data, sym["offset"] + 24 * i)[0])
            for i in range(sym["size"] // 24)]


def read_cubin(data: bytes) -> dict[str, dict[str, int]]:
    """``{kernel: {"registers", "frame_bytes", "static_shared_bytes"}}`` of one cubin's
    ``__global__`` functions (the names ending ``_cuda_kernel_forward`` / ``_backward``)."""
    secs = _sections(data)
    names = _symbols(data, secs)
    attrs: dict[str, dict[str, int]] = {}
    for info in (s for s in secs if s["name"] == ".nv.info"):
        p, end = info["offset"], info["offset"] + info["size"]
        while p < end:
            fmt, attr = data[p], data[p + 1]
            p += 2
            if fmt == _EIFMT_SVAL:
                size, = struct.unpack_from("<H", data, p)
                payload = data[p + 2:p + 2 + size]
                p += 2 + size
                if attr in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE) and size == 8:
                    idx, value = struct.unpack("<II", payload)
                    key = "registers" if attr == EIATTR_REGCOUNT else "frame_bytes"
                    attrs.setdefault(names[idx], {})[key] = value
            elif fmt == _EIFMT_HVAL:
                p += 2
            elif fmt == _EIFMT_BVAL:
                p += 1
            elif fmt != _EIFMT_NVAL:
                raise ValueError(f".nv.info: unknown attribute format {fmt:#x} at byte {p - 2}")
    kernels = {}
    for name, a in attrs.items():
        if not re.search(r"_cuda_kernel_(forward|backward)$", name):
            continue
        shared = next((s["size"] for s in secs if s["name"] == f".nv.shared.{name}"), 0)
        kernels[name] = {"registers": a.get("registers", 0), "frame_bytes": a.get("frame_bytes", 0),
                         "static_shared_bytes": shared}
    return kernels


_SIGNATURE = re.compile(r'extern "C" __global__ void (\w+)\((.*?)\)', re.S)


def overload_labels(cu_source: str) -> dict[str, str]:
    """Kernel -> the array element types of its CUDA signature (``float16+float32``)."""
    labels = {}
    for name, params in _SIGNATURE.findall(cu_source):
        dtypes = sorted(set(re.findall(r"array_t<wp::(\w+)>", params)))
        labels[name] = "+".join(dtypes) if dtypes else "-"
    return labels


@dataclass
class KernelRow:
    module: str
    kernel: str
    overload: str
    block: int
    registers: int
    frame_bytes: int
    static_shared_bytes: int
    dynamic_shared_bytes: int
    occupancy: float
    blocks_per_sm: int
    limiter: str


def bundle_resources(bundle: Path, *, sm: SmLimits = SM90) -> list[KernelRow]:
    """Every kernel of every module of ``bundle`` (its ``manifest.json``)."""
    manifest = json.loads((bundle / "manifest.json").read_text())
    rows = []
    for module, entry in sorted(manifest["modules"].items()):
        folder = bundle / module
        for arch_name, binary in sorted(entry["binaries"].items()):
            if not binary.endswith(".cubin"):
                continue  # a PTX binary carries no register allocation
            data = (folder / binary).read_bytes()
            stem = binary.split(f".{arch_name}.")[0]
            meta_path, cu_path = folder / f"{stem}.meta", folder / f"{stem}.cu"
            meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
            labels = overload_labels(cu_path.read_text()) if cu_path.is_file() else {}
            block = int(entry["block_dim"])  # every manifest module records the block size it was built for
            for name, r in sorted(read_cubin(data).items()):
                dynamic = int(meta.get(f"{name}_smem_bytes", 0))
                occ, blocks, limiter = occupancy(block=block, registers=r["registers"],
                                                 shared_bytes=r["static_shared_bytes"] + dynamic, sm=sm)
                key = re.sub(r"_[0-9a-f]{8}_cuda_kernel_(forward|backward)$", r" (\1)", name)
                rows.append(KernelRow(module=module, kernel=key, overload=labels.get(name, "?"), block=block,
                                      registers=r["registers"], frame_bytes=r["frame_bytes"],
                                      static_shared_bytes=r["static_shared_bytes"], dynamic_shared_bytes=dynamic,
                                      occupancy=occ, blocks_per_sm=blocks, limiter=limiter))
    return rows


def to_markdown(rows: list[KernelRow], *, title: str) -> str:
    lines = [f"# {title}", "",
             "| module | kernel | overload | block | regs | frame B | static smem B | dynamic smem B | "
             "blocks/SM | occupancy | limited by |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.module} | {r.kernel} | {r.overload} | {r.block} | {r.registers} | {r.frame_bytes} | "
                     f"{r.static_shared_bytes} | {r.dynamic_shared_bytes} | {r.blocks_per_sm} | "
                     f"{r.occupancy:.0%} | {r.limiter} |")
    spills = [r for r in rows if r.frame_bytes]
    lines += ["", f"{len(rows)} kernels; {len(spills)} with a local-memory frame (spills or stack arrays)"
              + (": " + ", ".join(sorted({f'{r.module}.{r.kernel}' for r in spills})) if spills else "") + "."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path, help="a twins-rt build-kernels output folder (with manifest.json)")
    ap.add_argument("--out", type=Path, default=None, help="folder for kernel-resources.json/.md (default: print)")
    args = ap.parse_args(argv)
    if not (args.bundle / "manifest.json").is_file():
        print(f"kernel_resources.py: bundle must be a build-kernels folder with manifest.json, "
              f"got {args.bundle}", file=sys.stderr)
        return 2
    rows = bundle_resources(args.bundle)
    md = to_markdown(rows, title=f"Kernel resources of {args.bundle.name} (sm_90 occupancy)")
    if args.out is None:
        print(md)
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "kernel-resources.json").write_text(json.dumps([asdict(r) for r in rows], indent=1))
    (args.out / "kernel-resources.md").write_text(md)
    print(f"{len(rows)} kernels -> {args.out}/kernel-resources.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
