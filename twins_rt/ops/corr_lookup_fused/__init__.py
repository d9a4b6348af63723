"""Fused correlation lookup without the volume.

``corr_lookup_fused(f1, f2, coords, num_levels, radius, *, mode, backend=None)`` returns
``corr_lookup(corr_pyramid(corr_volume(f1, f2, mode), L, mode), coords, r, mode)`` up to
float rounding, in O(B*C*H*W + output) memory. The target features are pooled in torch
(one cheap pooling per level; autograd carries the pooled gradients back to ``f2``), unless
the backend's kernels pool for this mode (``Backend.pooled_fused_modes``: Warp and OpenCL
stereo, which then get ``f2`` itself and ``num_levels``); the kernels correlate ``f1`` with the pooled
levels only at the ``2r+2`` (stereo) or ``(2r+2)**2`` (flow) integer positions each window
needs. ``coords`` gets no gradient.
Non-finite / huge coordinates follow ``corr_lookup``'s policy (NaN or +-Inf: NaN output,
no gradient; huge finite: 0). ``C = 0`` raises ``ValueError`` in every backend.

This file never names the library ``torch``: the package's ``torch`` attribute is its torch
backend module once that is imported (see ``corr_volume``).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, bfloat16, cat, float16, float32

from twins_rt.ops import _cases, _checks
from twins_rt.ops._registry import BACKENDS, assume_constant_result, backend_module, select_backend
from twins_rt.ops._spec import BenchCase, BenchInputs, Case, OpSpec, register
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.corr_lookup import check_coords_dtype, lookup_shape
from twins_rt.ops.corr_lookup_fused import reference
from twins_rt.ops.corr_volume.reference import check_channels


def corr_lookup_fused(f1: Tensor, f2: Tensor, coords: Tensor, num_levels: int,
                      radius: int, *, mode: str, backend: str | None = None,
                      target_levels: Tensor | None = None) -> Tensor:
    """Correlation-pyramid lookup computed straight from features.

    Args:
        f1, f2: ``(B, C, H, W)`` target / source features (same shape, dtype, device).
        coords: stereo ``(B, 1, H, W)`` / flow ``(B, 2, H, W)`` level-0 target positions
            (a constant: no gradient).
        num_levels: pyramid levels ``1 <= L <= 1 + floor(log2(s))``, ``s`` the smallest
            target size of ``f2`` (stereo ``W``, flow ``min(H, W)``): a deeper level is empty.
        radius: window half-size ``0 <= r <= max(t, 4)``, ``t`` the largest target size
            (stereo ``W``, flow ``max(H, W)``): a farther tap reads 0 on every level for a
            coordinate inside the image, and the output grows as ``(2r+1)`` (flow
            ``(2r+1)**2``); 4 (RAFT's radius) is always accepted. Beyond either limit:
            ``ValueError`` naming the argument and the limit.
        target_levels: what :func:`corr_lookup_fused_levels` returned for this ``f2`` and these
            arguments: the pooling the chosen backend's kernels would make at this call, made once
            for the many lookups of one ``f2`` (a RAFT-Stereo model's iterations; D-70). A cache,
            not an input: no gradient flows through it, the results are the same without it (the
            same values, pooled in the kernels' order), and a backend (or kernel) that reads no
            such buffer ignores it. It must be this ``f2``'s, unchanged since: a lookup cannot
            tell another tensor's. ``None``: pool at the call.

    Returns the tensor :func:`corr_lookup` would return. Gradients flow to ``f1``, ``f2``.
    """
    _checks.mode(mode)
    _checks.tensor("f1", f1, ndim=4)
    _checks.tensor("f2", f2, ndim=4)
    _checks.same(("f1", "f2"), (f1, f2))
    _checks.tensor("coords", coords, ndim=4)
    _checks.dim("coords", coords, 1, 1 if mode == "stereo" else 2, f"{mode} coordinates")
    if coords.device != f1.device:
        raise ValueError(f"coords must be on the device of f1 ({f1.device}), got {coords.device}")
    check_coords_dtype(coords, f1.dtype, "f1")
    if coords.shape[0] != f1.shape[0] or coords.shape[2:] != f1.shape[2:]:
        raise ValueError(f"coords must be (B, {coords.shape[1]}, H, W) = "
                         f"{(f1.shape[0], coords.shape[1], *f1.shape[2:])} to match f1, got {tuple(coords.shape)}")
    _checks.non_negative_int("num_levels", num_levels, minimum=1)
    _checks.non_negative_int("radius", radius)
    # the size-driving arguments, bounded by the input before anything is allocated
    target = f2.shape[3:] if mode == "stereo" else f2.shape[2:]
    _checks.num_levels(num_levels, sizes=target, what="f2 target size")
    _checks.radius(radius, extent=max(target), what="f2 target size")

    if target_levels is not None:
        _checks.tensor("target_levels", target_levels, ndim=4)
        if target_levels.device != f2.device or target_levels.shape[:3] != f2.shape[:3]:
            raise ValueError(f"target_levels must be (B, C, H, *) = {(*f2.shape[:3], '*')} on {f2.device} as "
                             f"corr_lookup_fused_levels(f2, ...) returns it, got {tuple(target_levels.shape)} on "
                             f"{target_levels.device}")

    def call(chosen: str) -> KernelCall:
        if mode in BACKENDS[chosen].pooled_fused_modes:
            check_pool_size(f2, num_levels, mode=mode)
            if target_levels is not None and mode in BACKENDS[chosen].prepared_fused_modes:
                return KernelCall((f1, coords.detach(), f2, target_levels.detach()),
                                  dict(radius=radius, mode=mode, num_levels=num_levels, prepared=True))
            return KernelCall((f1, coords.detach(), f2), dict(radius=radius, mode=mode, num_levels=num_levels))
        return KernelCall((f1, coords.detach(), *pool_targets(f2, num_levels, mode=mode)),
                          dict(radius=radius, mode=mode))

    return dispatch("corr_lookup_fused", backend, device=f1.device, dtype=f1.dtype,
                    features=dict(mode=mode, radius=radius, num_levels=num_levels, channels=f1.shape[1]), call=call)


def corr_lookup_fused_levels(f2: Tensor, num_levels: int, radius: int, *, mode: str,
                             backend: str | None = None) -> Tensor | None:
    """The pooling of ``f2`` that :func:`corr_lookup_fused` with these arguments would make at
    every call on the backend it would choose, made once (decision D-70): pass it as that call's
    ``target_levels``. ``None`` where that backend and kernel pool nothing ahead (the torch
    backend, whose levels ``torch.compile`` fuses into the lookup; flow; a kernel that reads no
    level buffer). Built in torch ops (``torch.compile`` traces and fuses them), detached (the
    lookup's gradient to ``f2`` is complete without it), in the kernels' accumulator dtype: the
    backend's ``levels_layout`` gives its first level, padding and summation order, so the
    buffer holds the values the kernels would pool, bit for bit (each level position the mean
    of the ``2**l`` level-0 values it pools: kernel 2**l, stride 2**l, floor).

    The buffer stands for this ``f2`` as it is now: a lookup given it reads it as ``f2``'s
    levels and cannot tell (one from another ``f2``, or from this one before an in-place
    change, gives that tensor's levels)."""
    _checks.mode(mode)
    _checks.tensor("f2", f2, ndim=4)
    _checks.non_negative_int("num_levels", num_levels, minimum=1)
    _checks.non_negative_int("radius", radius)
    chosen = select_backend("corr_lookup_fused", backend, f2.device, f2.dtype, mode=mode, radius=radius,
                            num_levels=num_levels, channels=f2.shape[1])
    if mode not in chosen.prepared_fused_modes:
        return None
    check_pool_size(f2, num_levels, mode=mode)
    first, pad, used, nested = _levels_layout(chosen.name, radius, num_levels, f2.shape[3])
    if not used:
        return None
    x = f2.detach()
    x = x.float() if x.dtype in (float16, bfloat16) else x  # the kernels' accumulator dtype
    w2 = x.shape[3]
    parts = []
    for level in range(first, num_levels):
        span, wl = 1 << level, w2 >> level
        seg = x[..., :wl * span]
        if nested:  # in pairs of pairs, as the kernel adds them
            for _ in range(level):
                seg = seg[..., 0::2] + seg[..., 1::2]
            total = seg
        else:  # left to right, as the kernel adds them
            seg = seg.unflatten(-1, (wl, span))
            total = seg[..., 0]
            for j in range(1, span):
                total = total + seg[..., j]
        pooled = total * (1.0 / span)  # a power of two: the kernel's scaling, exact
        parts.append(F.pad(pooled, (pad, pad)) if pad else pooled)
    return cat(parts, dim=-1)


@assume_constant_result
def _levels_layout(backend: str, radius: int, num_levels: int, target_width: int) -> tuple[int, int, int, int]:
    """The backend's ``levels_layout`` (its module's switches, read once: a constant to
    ``torch.compile``)."""
    return backend_module("corr_lookup_fused", backend).levels_layout(radius, num_levels, target_width)


def check_pool_size(f2: Tensor, num_levels: int, *, mode: str) -> None:
    """``ValueError`` unless every level of ``f2``'s pyramid keeps at least one position (the
    check of :func:`pool_targets`, for backends that pool in their kernels)."""
    check_channels(f2)
    w, h = f2.shape[-1], f2.shape[-2]
    for _ in range(num_levels - 1):
        if mode == "stereo":
            if w < 2:
                raise ValueError(f"f2 width {f2.shape[-1]} is too small for num_levels={num_levels}")
        elif w < 2 or h < 2:
            raise ValueError(f"f2 size {tuple(f2.shape[-2:])} is too small for num_levels={num_levels}")
        w, h = w // 2, h // 2


def pool_targets(f2: Tensor, num_levels: int, *, mode: str) -> list[Tensor]:
    """Target features pooled as the pyramid pools the volume (kernel 2, stride 2, floor): the
    levels every backend that does not pool in its kernels gets (torch always)."""
    check_pool_size(f2, num_levels, mode=mode)
    levels = [f2]
    for _ in range(num_levels - 1):
        if mode == "stereo":
            levels.append(F.avg_pool2d(levels[-1], (1, 2), (1, 2)))
        else:
            levels.append(F.avg_pool2d(levels[-1], 2, 2))
    return levels


def launcher_levels(levels: tuple[Tensor, ...], num_levels: int | None, mode: str) -> int:
    """Pyramid levels of a kernel launcher's call, and the one input rule of every backend's
    launchers: in a mode the backend pools itself (``Backend.pooled_fused_modes``) ``levels`` is
    the level-0 ``(f2,)`` and ``num_levels`` is given; otherwise ``levels`` are the pooled
    levels and ``num_levels`` is None. (Both backends with kernels pool stereo and not flow:
    a level-``l`` flow tap would sum ``4**l`` features.)"""
    _checks.mode(mode)
    if mode == "stereo":
        if num_levels is None or len(levels) != 1:
            raise ValueError(f"stereo takes the level-0 f2 alone and num_levels (the kernels pool), "
                             f"got {len(levels)} target tensors and num_levels={num_levels!r}")
        return num_levels
    if num_levels is not None:
        raise ValueError(f"num_levels is for stereo's level-0 f2, got mode {mode!r}")
    return len(levels)


def _fake(f1: Tensor, coords: Tensor, *levels: Tensor, radius: int, mode: str, num_levels: int | None = None,
          prepared: bool = False) -> Tensor:
    # num_levels: the launcher pools the level-0 f2 itself (levels = (f2,), or (f2, buffer) prepared)
    count = len(levels) if num_levels is None else num_levels
    return f1.new_empty(lookup_shape(coords, count, radius=radius, mode=mode))


def _case(mode: str, b: int, c: int, h: int, w: int, levels: int, radius: int) -> Case:
    def build(gen, device, dtype):
        return {"f1": _cases.rand(gen, (b, c, h, w), device, dtype),
                "f2": _cases.rand(gen, (b, c, h, w), device, dtype),
                "coords": _cases.make_coords(gen, b, h, w, mode=mode, radius=radius, device=device, dtype=dtype)}

    return Case("corr_lookup_fused", f"{mode}-B{b}-C{c}-H{h}-W{w}-L{levels}-r{radius}", build,
                lambda x, be: corr_lookup_fused(x["f1"], x["f2"], x["coords"], levels, radius, mode=mode, backend=be),
                ("f1", "f2"),
                lambda x: reference.corr_lookup_fused(x["f1"], x["f2"], x["coords"], levels, radius, mode=mode))


def _bench_inputs(*, device, dtype, generator, mode: str, h: int, w: int, c: int, levels: int,
                  radius: int) -> BenchInputs:
    f1 = _cases.rand(generator, (1, c, h, w), device, dtype).requires_grad_(True)
    f2 = _cases.rand(generator, (1, c, h, w), device, dtype).requires_grad_(True)
    coords = _cases.lookup_centres(1 if mode == "stereo" else 2, h, w, device=device,
                                   generator=generator)
    # float32 positions beside half features, as the model passes them (check_coords_dtype)
    coords = coords.to(float32 if dtype in (float16, bfloat16) else dtype)
    return BenchInputs((f1, f2, coords, levels, radius), {"mode": mode})


def _bench(mode: str, label: str, h: int, w: int, c: int, *, quick: bool, half: bool = False,
           **more) -> BenchCase:
    """The lookup at the model's feature size ``h x w`` (1/4 of the image ``label``; flow ``/s8``
    at 1/8), 3 levels, radius 4; ``half``: float16 features, the dtype of a deployed fp16
    profile (coordinates stay float32)."""
    cdim, out_ch = (1, 3 * 9) if mode == "stereo" else (2, 3 * 81)
    volume = h * w * w if mode == "stereo" else (h * w) ** 2
    size = 2 if half else 4
    return BenchCase("corr_lookup_fused", f"{mode}-{label}-C{c}-L3-r4" + ("-fp16" if half else ""),
                     dict(mode=mode, h=h, w=w, c=c, levels=3, radius=4), _bench_inputs, quick=quick,
                     dtype=float16 if half else float32,
                     bytes_min=(2 * c * h * w + out_ch * h * w) * size + cdim * h * w * 4,
                     notes={"volume_MB": volume * 4 / 2**20}, **more)


def _bench_small(mode: str, h: int, w: int, c: int) -> BenchCase:
    return BenchCase("corr_lookup_fused", f"{mode}-{h}x{w}-C{c}",
                     dict(mode=mode, h=h, w=w, c=c, levels=3, radius=4), _bench_inputs)


# The model's shapes at 640x320 (C96 the Tiny backbone's channels, 128 / 192 the larger ones'),
# KITTI's 1248x384 and flow at strides 8 and 4. Memory targets: the stereo lookup within 1/4
# of the reference's volume + pyramid + lookup, the flow lookup within 1/20.
BENCH_CASES = (
    _bench("stereo", "640x320", 80, 160, 96, quick=True, labels={"memory": "corr_lookup_fused/stereo",
                                                                  "ncu": "fused-stereo-640x320-C96"},
           memory_target=0.25, small=_bench_small("stereo", 20, 40, 24)),
    # the dtype the fp16 profiles run it in: on the H100 the row kernel took 0.178 ms a call in
    # the compiled fp16 model against 0.126 ms for this float32 case
    _bench("stereo", "640x320", 80, 160, 96, quick=True, half=True, benchmarks=frozenset({"ops"})),
    _bench("stereo", "640x320", 80, 160, 128, quick=False, benchmarks=frozenset({"ops"})),
    _bench("stereo", "640x320", 80, 160, 192, quick=False, benchmarks=frozenset({"ops"})),
    _bench("stereo", "KITTI1248x384", 96, 312, 96, quick=True, benchmarks=frozenset({"ops"})),
    _bench("flow", "640x320/s8", 40, 80, 96, quick=True, benchmarks=frozenset({"ops"})),
    _bench("flow", "640x320/s4", 80, 160, 96, quick=True, labels={"memory": "corr_lookup_fused/flow",
                                                                   "ncu": "fused-flow-s4-C96"},
           memory_target=1 / 20, small=_bench_small("flow", 20, 40, 24)),
)

SPEC = register(OpSpec(
    name="corr_lookup_fused", package=__name__, function=corr_lookup_fused, reference=reference.corr_lookup_fused,
    fake=_fake,
    cases={
        "gradcheck": lambda: [_case("stereo", 1, 3, 2, 7, 2, 1), _case("flow", 1, 2, 4, 5, 2, 1)],
        "test": lambda: [
            _case("stereo", 2, 8, 3, 13, 3, 4), _case("stereo", 1, 5, 4, 7, 1, 0),
            _case("stereo", 2, 33, 5, 17, 3, 1), _case("stereo", 1, 4, 2, 37, 5, 2),
            _case("stereo", 1, 3, 2, 203, 3, 4), _case("stereo", 1, 2, 1, 1100, 2, 1),
            _case("flow", 2, 4, 5, 7, 1, 0),
            _case("flow", 1, 8, 6, 9, 3, 4), _case("flow", 2, 5, 8, 8, 2, 2),
        ],
    },
    # H100 forward at the model's shapes: warp 0.50-0.53 ms vs torch 1.03-1.13 ms (stereo), 1.42 vs
    # 3.46 ms (flow) (benchmarks/results/h100-2026-12-13-run1/ops.md); confirmed stereo 0.562 vs
    # 1.148 ms (benchmarks/results/h100-2026-12-16-session2/part2/ops/ops.md)
    auto_priority={"cuda": ("warp", "torch")},
    verify_torch=True,  # torch's no-volume path is not the reference's volume + pyramid + lookup
    tune_rank=0,
    bench_cases=BENCH_CASES,
))
