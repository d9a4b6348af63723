"""Warp launchers of the fused (no-volume) lookup (kernels: ``kernels/warp/corr_lookup_fused.py``).

Stereo takes the level-0 ``f2`` alone and pools inside its kernels (the registry's
``pooled_fused_modes``: the public function passes ``(f1, coords, f2)`` and ``num_levels``).
Forward, the ``stereo_forward`` switch (decision D-50):

- ``gather`` (the default, ``r <= 4``): ``stereo_pool_levels`` packs levels 2 .. into one
  accumulator-dtype buffer (``W/4 + W/8 + ..`` positions a row; no launch for fewer than 3
  levels), then ``stereo_lookup_levels``: a thread per (pixel, level) with its ``2r+2`` dot
  products in registers, level 0 from ``f2``, level 1 pooled on the fly, deeper levels from
  the packed buffer;
- ``taps`` (opt-in, ``r <= 4``): the same packed levels, then ``stereo_lookup_taps``: the
  gather forward with each (pixel, level) split over ``PARTS`` threads, a third of its
  outputs each (the gather kernel's 51,200 threads at 640x320 / 4 leave an H100 latency-bound:
  16 % of its issue rate, 7 % of DRAM in ncu);
- ``window`` (opt-in, ``r <= 4``, ``L <= 4``; D-66): ``stereo_pool_window`` writes every level
  (level 0 too), each row between ``PAD`` zeros, into one buffer, then ``stereo_lookup_window``:
  the taps forward reading each channel's ``PTAPS`` targets as one window (a vector view), no
  per-tap clamp or address;
- ``rows``: ``corr_lookup_fused_tile.stereo_lookup_rows`` (a block per row strip:
  the pooled target row in shared memory) where ``r <= 4``, ``L <= 4`` and the target row has
  at most ``WROW`` positions;
- ``pooled``, and every case the others' limits leave: ``stereo_lookup_pooled`` (a thread per
  four outputs, pooling from global memory).

No ``D`` buffer. Backward is ``stereo_interp_bwd`` into ``gD``, then the ``stereo_backward``
switch's choice, or past its limits the next of these that fits (:func:`stereo_backward_kernel`;
``auto``, the default, is ``levels``, or ``strips`` under ``torch.use_deterministic_algorithms``):

- ``matrix`` (opt-in, target rows of at most :data:`MATRIX_WMAX` positions; D-72): per chunk of
  rows, ``stereo_grad_matrix`` writes each row's ``(W, W_2)`` coefficient matrix (every level's
  taps, the pooling's adjoint folded in), then two GEMMs a row (torch's ``bmm``: cuBLAS on
  CUDA) give ``g_f1`` and ``g_f2``; no atomics;
- ``chunks`` (opt-in, ``r <= 4``): ``levels`` with ``stereo_grad_chunks``, a thread per ``GCPT``
  channels of a pixel, one after the other, so each pixel's ``gD`` row is read from L2 once
  and from the thread's L1 after that (D-59);
- ``levels`` (``r <= 4``): ``stereo_grad_levels`` (a thread per element: ``g_f1`` gathered from
  the levels the gather forward reads, the packed levels made again; each tap's ``gD * f1``
  added with coalesced ``atomic_add`` to its level's row of a zeroed accumulator buffer), then
  ``stereo_unpool_grad`` (the pooling's adjoint, ``g_f2`` written once);
- ``gather`` (``r <= 4``, ``L <= 4``, rows of at most ``WROW`` positions; D-50):
  ``stereo_grad_levels`` for ``g_f1`` alone and ``corr_lookup_fused_tile.stereo_grad_f2_rows``
  (a block per row and ``GCH`` channels, levels in shared memory, ``g_f2`` stored once);
- ``corr_lookup_fused_tile.stereo_grad_strips`` (a block per target row, coefficients once
  per pixel, no atomics, deterministic) where the window fits ``KMAX``;
- ``corr_lookup_fused_tile.grad_rows`` (a block per channel row, ``g_f2`` reduced in shared
  memory, no global atomics) for rows of up to ``WMAX`` (1024) positions;
- ``grad_pooled`` (global atomics) above that.

The ``stereo_forward`` / ``stereo_backward`` switches (``[kernels]``, ``TWINS_RT_STEREO_*``)
select the other kernels for A/B timing. No per-level gradient buffer exists.

Flow keeps the pooled levels as inputs (a level-``l`` flow tap would sum ``4**l``
features). Forward, two passes: ``flow_dots`` fills ``D`` (the ``(2r+2)**2`` dot products
per pixel and level, accumulator dtype, O(output) memory; one launch per group of four
levels), then ``flow_interp`` interpolates ``D`` into the output (one launch). Backward:
``flow_interp_bwd`` (deterministic gather into ``gD``, the ``1/sqrt(C)`` applied inside),
then ``grad`` (per group of four levels): ``g_f1`` deterministic, ``g_f2_l`` by
float32/float64 ``atomic_add`` (float16 inputs get float32 buffers, cast at the end).
``coords`` gets no gradient. The volume is never allocated.
"""

from __future__ import annotations

import math

import torch

from twins_rt import kernel_config
from twins_rt.ops import _warp_runtime as rt
from twins_rt.ops.corr_lookup_fused import launcher_levels
from twins_rt.ops.corr_volume.reference import check_channels

_GROUP = 4

# channels per block of stereo_grad_strips: C = 96 at batch 1 and H = 80 gives 480 blocks, not
# 80 (each group rebuilds the strip's coefficients: a few syncs and (2r+3) * 2**(L-1) reads a pixel)
STRIPS_CHANNELS = 16

# widest level-0 target row whose stereo g_f2 one block reduces: None = kernels/warp/corr_lookup_fused_tile.py's
# WMAX (its shared tile); tests set a smaller value to force the atomic fallback
ROW_TILE_MAX: int | None = None

#: the ``matrix`` backward: bytes of coefficient matrix a chunk of rows may hold at least (or
#: ``f1``'s size, if larger; tests set a small value to force several chunks)
MATRIX_BYTES = 32 * 2**20
#: widest target row it serves; wider rows take the next backward (its dense GEMMs grow as
#: ``W * W_2`` a row, the taps as ``W * L * (2r+2)``)
MATRIX_WMAX = 1024


def _taps(radius: int, mode: str) -> int:
    n = 2 * radius + 2
    if mode == "stereo":
        return n
    if mode == "flow":
        return n * n
    raise ValueError(f"mode must be 'stereo' or 'flow', got {mode!r}")


def _groups(levels: tuple[torch.Tensor, ...]) -> list[tuple[int, list[torch.Tensor]]]:
    out = []
    for l0 in range(0, len(levels), _GROUP):
        group = list(levels[l0:l0 + _GROUP])
        out.append((l0, group + [group[0]] * (_GROUP - len(group))))
    return out


def _row_tiles_fit(radius: int, num_levels: int, target_width: int, tile_module) -> bool:
    """The limits of the row-tiled stereo kernels (``stereo_lookup_rows``, ``stereo_grad_f2_rows``):
    ``2r+2 <= TAPS`` taps, ``LMAX`` levels, target rows of ``WROW`` positions."""
    return (2 * radius + 2 <= tile_module.TAPS and num_levels <= tile_module.LMAX
            and target_width <= tile_module.WROW)


def stereo_forward_kernel(radius: int, num_levels: int, target_width: int, module, tile_module) -> str:
    """The kernel this stereo forward runs: the ``stereo_forward`` switch's choice where the
    case fits its limits (``gather`` and ``rows``: ``2r+2 <= TAPS``; ``rows`` also ``LMAX``
    levels and target rows of ``WROW`` positions), else ``pooled`` (any size)."""
    choice = kernel_config.get("stereo_forward")
    parted = -(-(2 * radius + 1) // module.PARTS) + 1 <= module.PTAPS  # taps and window split a level alike
    if choice == "gather":
        fits = 2 * radius + 2 <= module.TAPS
    elif choice == "taps":
        fits = parted
    elif choice == "window":
        fits = parted and num_levels <= module.WLEVELS
    elif choice == "rows":
        fits = _row_tiles_fit(radius, num_levels, target_width, tile_module)
    elif choice == "pooled":
        fits = True
    else:
        raise ValueError(f"stereo_forward must be {kernel_config.SWITCHES['stereo_forward'].expected}, got {choice!r}")
    return choice if fits else "pooled"


def _packed_layout(num_levels: int) -> tuple[int, int, int, int]:
    """:func:`levels_layout` of the packed levels (``stereo_pool_levels``: gather, taps and the
    levels backward read them)."""
    k = rt.kernels("corr_lookup_fused")
    return int(k.PACK0), 0, int(num_levels > k.PACK0), 0


def _window_layout() -> tuple[int, int, int, int]:
    """:func:`levels_layout` of the window forward's padded levels (``stereo_pool_window``)."""
    return 0, int(rt.kernels("corr_lookup_fused").PAD), 1, 1


def levels_layout(radius: int, num_levels: int, target_width: int) -> tuple[int, int, int, int]:
    """``(first level, padding, used, nested)`` of the level buffer this stereo forward reads, for
    ``corr_lookup_fused_levels`` (D-70): gather and taps read levels ``PACK0 ..`` side by side
    (``stereo_pool_levels``), window every level between ``PAD`` zeros (``stereo_pool_window``);
    ``used`` 0 where the kernel reads no buffer (rows, pooled; gather and taps below
    ``PACK0 + 1`` levels). A level-``l`` position is the sum of the ``2**l`` level-0 values it
    pools times ``2**-l``, summed as the kernel sums them: left to right (``stereo_pool_levels``)
    or, ``nested``, in pairs of pairs (``stereo_pool_window``), so a buffer built to this layout
    holds the kernel's values bit for bit."""
    k = rt.kernels("corr_lookup_fused")
    kernel = stereo_forward_kernel(radius, num_levels, target_width, k, rt.kernels("corr_lookup_fused_tile"))
    if kernel in ("gather", "taps"):
        return _packed_layout(num_levels)
    if kernel == "window":
        return _window_layout()
    if kernel in ("rows", "pooled"):
        return 0, 0, 0, 0
    raise ValueError(f"unknown stereo forward kernel {kernel!r}")


def _layout_width(w2: int, num_levels: int, layout: tuple[int, int, int, int]) -> int:
    """Positions a row of a ``layout`` buffer holds for a target row of ``w2``."""
    first, pad, _, _ = layout
    return sum((w2 >> l) + 2 * pad for l in range(first, num_levels))


def _given_levels(given: torch.Tensor | None, f2: torch.Tensor, num_levels: int,
                  layout: tuple[int, int, int, int]) -> torch.Tensor | None:
    """``given`` where it is the ``layout`` buffer for ``f2`` (its shape and the accumulator
    dtype), else None: a buffer built for another kernel choice (a switch changed between the
    two calls) is not read, and the kernels pool as without one."""
    b, c, h, w2 = f2.shape
    if (given is None or not layout[2] or given.shape != (b, c, h, _layout_width(w2, num_levels, layout))
            or given.dtype != rt.acc_dtype(f2.dtype)):
        return None
    return given


def _packed_levels(f2: torch.Tensor, num_levels: int, given: torch.Tensor | None = None) -> torch.Tensor:
    """Levels ``PACK0 ..`` of ``f2`` packed by ``stereo_pool_levels`` (accumulator dtype; a
    one-position placeholder and no launch for fewer levels), or ``given`` where it holds them
    already (``corr_lookup_fused_levels``)."""
    layout = _packed_layout(num_levels)
    made = _given_levels(given, f2, num_levels, layout)
    if made is not None:
        return made
    k = rt.kernels("corr_lookup_fused")
    b, c, h, w2 = f2.shape
    packed = _layout_width(w2, num_levels, layout)
    pooled = torch.empty((b, c, h, max(packed, 1)), device=f2.device, dtype=rt.acc_dtype(f2.dtype))
    if packed:
        rt.launch(k.stereo_pool_levels, (b, c, h, packed), [rt.arr(f2), rt.arr(pooled), num_levels,
                                                             rt.acc(f2.dtype, 1.0)], f2.device)
    return pooled


def _stereo_gather(f1: torch.Tensor, coords: torch.Tensor, f2: torch.Tensor, out: torch.Tensor, radius: int,
                   num_levels: int, scales: list, *, parts: bool, given: torch.Tensor | None = None) -> None:
    """The ``gather`` forward (the packed levels, then ``stereo_lookup_levels``), or with
    ``parts`` the ``taps`` forward (``stereo_lookup_taps``: ``PARTS`` threads a pixel and level);
    ``given``: the packed levels made already (``corr_lookup_fused_levels``)."""
    k = rt.kernels("corr_lookup_fused")
    b, _, h, w = f1.shape
    pooled = _packed_levels(f2, num_levels, given)
    kernel, rows = (k.stereo_lookup_taps, num_levels * k.PARTS) if parts else (k.stereo_lookup_levels, num_levels)
    rt.launch(kernel, (b, rows, h, w),
              [rt.arr(f1), rt.arr(coords), rt.arr(f2), rt.arr(pooled), rt.arr(out), radius, *scales], f1.device)


def _stereo_window(f1: torch.Tensor, coords: torch.Tensor, f2: torch.Tensor, out: torch.Tensor, radius: int,
                   num_levels: int, scales: list, *, given: torch.Tensor | None = None) -> None:
    """The ``window`` forward (D-66): ``stereo_pool_window`` writes every level, padded, into one
    accumulator-dtype buffer (or ``given``, that buffer made already: ``corr_lookup_fused_levels``),
    which ``stereo_lookup_window`` reads as overlapping vectors of ``PTAPS`` positions (a strided
    view: element ``x`` starts at position ``x``)."""
    k = rt.kernels("corr_lookup_fused")
    b, c, h, w2 = f2.shape
    total = _layout_width(w2, num_levels, _window_layout())
    pyr = _given_levels(given, f2, num_levels, _window_layout())
    if pyr is None:
        pyr = torch.empty((b, c, h, total), device=f2.device, dtype=rt.acc_dtype(f2.dtype))
        rt.launch(k.stereo_pool_window, (b, c, h, -(-w2 // 8)), [rt.arr(f2), rt.arr(pyr), num_levels, scales[0]],
                  f2.device)
    pyr = rt.aligned16(pyr)
    sb, sc, sh, _ = pyr.stride()
    win = pyr.as_strided((b, c, h, total - k.PTAPS + 1, k.PTAPS), (sb, sc, sh, 1, 1))
    rt.launch(k.stereo_lookup_window, (b, num_levels * k.PARTS, f1.shape[2], f1.shape[3]),
              [rt.arr(f1), rt.arr(coords), rt.arr_vec(win, k.PTAPS), rt.arr(out), w2, radius, *scales], f1.device)


def stereo_backward_kernel(radius: int, num_levels: int, target_width: int, tile_module) -> str:
    """The kernel this stereo backward runs after ``stereo_interp_bwd``: the ``stereo_backward``
    switch's choice where the case fits its limits, else the next one that fits: ``chunks`` and
    ``levels`` (``2r+2 <= TAPS``), ``gather`` (that, ``LMAX`` levels and target rows of ``WROW``
    positions), ``strips`` (a window of at most ``KMAX`` positions a pixel), ``rows`` (target
    rows of ``WMAX`` positions, or :data:`ROW_TILE_MAX`), ``atomic`` (any size)."""
    choice = kernel_config.get("stereo_backward")
    order = ("matrix", "chunks", "levels", "gather", "strips", "rows")
    if choice == "auto":
        # D-55: levels is the fastest measured; its g_f2 sums by atomics in no fixed order on
        # CUDA, so a process that asked torch for deterministic algorithms gets strips
        choice = "strips" if torch.are_deterministic_algorithms_enabled() else "levels"
    elif choice not in order:
        raise ValueError(f"stereo_backward must be {kernel_config.SWITCHES['stereo_backward'].expected}, got {choice!r}")
    row_max = tile_module.WMAX if ROW_TILE_MAX is None else min(ROW_TILE_MAX, tile_module.WMAX)
    gathered = 2 * radius + 2 <= tile_module.TAPS  # chunks and levels run the same element code
    fits = {"matrix": target_width <= MATRIX_WMAX, "chunks": gathered, "levels": gathered,
            "gather": _row_tiles_fit(radius, num_levels, target_width, tile_module),
            "strips": (2 * radius + 3) * 2 ** (num_levels - 1) - 1 <= tile_module.KMAX,
            "rows": target_width <= row_max}
    for kernel in order[order.index(choice):]:
        if fits[kernel]:
            return kernel
    return "atomic"


def matrix_rows(batch: int, height: int, width: int, row_width: int, itemsize: int, budget: int) -> int:
    """Rows a chunk of the ``matrix`` backward: its ``(B, R, W, row_width)`` coefficient matrix
    (``row_width``: ``W_2`` padded to whole vectors) within ``budget`` bytes, at least one row."""
    return max(1, min(height, budget // max(batch * width * row_width * itemsize, 1)))


def _stereo_matrix_backward(gdots: torch.Tensor, f1: torch.Tensor, coords: torch.Tensor, f2: torch.Tensor, *,
                            radius: int, num_levels: int,
                            needs_grad: tuple[bool, ...]) -> tuple[torch.Tensor | None, None, torch.Tensor | None]:
    """The ``matrix`` backward (D-72): per chunk of rows, ``stereo_grad_matrix`` writes each row's
    ``(W, W_2)`` coefficient matrix ``A`` (every level's taps, the pooling's adjoint folded in),
    then per image two batched GEMMs over the chunk's rows, ``g_f1 = f2 A^T`` and ``g_f2 = f1 A``
    (torch's ``bmm``: cuBLAS on CUDA, at torch's float32 matmul precision, as the reference's
    ``einsum``), in the accumulator dtype; the GEMMs read and write the ``(B, C, H, W)``
    tensors through strided views, no copy. One buffer holds a chunk's matrices, at most
    :data:`MATRIX_BYTES` or ``f1``'s size in the accumulator dtype, whichever is larger, and
    always one row (``B * W * W_2p`` values), so memory stays O(B*C*H*W) for rows of up to
    :data:`MATRIX_WMAX` positions. No atomics: deterministic for a fixed GEMM."""
    k = rt.kernels("corr_lookup_fused")
    acc = rt.acc_dtype(f1.dtype)
    b, c, h, w = f1.shape
    w2 = f2.shape[3]
    want1, want2 = needs_grad[0], needs_grad[2]
    if not (want1 or want2):
        return None, None, None
    itemsize = torch.finfo(acc).bits // 8
    vecs = -(-w2 // k.MP)
    rows = matrix_rows(b, h, w, vecs * k.MP, itemsize, max(MATRIX_BYTES, f1.numel() * itemsize))
    f2a = f2.to(acc) if want1 else None
    f1a = f1.to(acc) if want2 else None
    gf1 = torch.empty(f1.shape, device=f1.device, dtype=acc) if want1 else None
    gf2 = torch.empty(f2.shape, device=f1.device, dtype=acc) if want2 else None
    ga, ca = rt.arr(gdots.contiguous().view(-1)), rt.arr(coords)
    padded = torch.empty((b, rows, w, vecs, k.MP), device=f1.device, dtype=acc)  # every chunk's, in turn
    for y0 in range(0, h, rows):
        r = min(rows, h - y0)
        chunk = padded[:, :r]
        rt.launch(k.stereo_grad_matrix, chunk.shape[:4],
                  [ga, ca, rt.arr_vec(chunk, k.MP), y0, h, w2, radius, num_levels, rt.acc(f1.dtype, 1.0)], f1.device)
        amat = padded.view(b, rows, w, vecs * k.MP)[:, :r, :, :w2]
        for i in range(b):
            ys = slice(y0, y0 + r)
            if want1:  # (R, C, W2) @ (R, W2, W) into g_f1[i, :, ys] viewed (R, C, W)
                torch.bmm(f2a[i, :, ys].transpose(0, 1), amat[i].transpose(1, 2), out=gf1[i, :, ys].transpose(0, 1))
            if want2:  # (R, C, W) @ (R, W, W2) into g_f2[i, :, ys] viewed (R, C, W2)
                torch.bmm(f1a[i, :, ys].transpose(0, 1), amat[i], out=gf2[i, :, ys].transpose(0, 1))
    return (gf1.to(f1.dtype) if want1 else None), None, (gf2.to(f2.dtype) if want2 else None)


def rows_strip(threads: int, num_levels: int) -> int:
    """Pixels per block of ``stereo_lookup_rows``: the block's threads split over the levels,
    cut to a multiple of 32 where that leaves one, so every warp reads a single level."""
    strip = max(threads // num_levels, 1)
    return strip // 32 * 32 if strip >= 32 else strip


def _flow_dots(f1: torch.Tensor, coords: torch.Tensor, levels: tuple[torch.Tensor, ...], radius: int) -> torch.Tensor:
    k = rt.kernels("corr_lookup_fused")
    b, c, h, w = f1.shape
    taps = _taps(radius, "flow")
    dots = torch.empty((b, len(levels) * taps, h, w), device=f1.device, dtype=rt.acc_dtype(f1.dtype))
    cscale = rt.acc(f1.dtype, 1.0 / math.sqrt(c))
    fa, ca, da = rt.arr(f1), rt.arr(coords), rt.arr(dots)
    groups = (2 * radius + 2 + 4) // 5  # five taps of a row per thread
    for l0, group in _groups(levels):
        nl = min(_GROUP, len(levels) - l0)
        rt.launch(k.flow_dots, (b, nl * (2 * radius + 2) * groups, h, w),
                  [fa, ca, *[rt.arr(g) for g in group], da, radius, l0 * taps, rt.acc(f1.dtype, 2.0 ** -l0), cscale],
                  f1.device)
    return dots


def forward(f1: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor, radius: int, mode: str,
            num_levels: int | None = None, prepared: bool = False) -> torch.Tensor:
    """``(B, L*(2r+1)[**2], H, W)``, equal to volume + pyramid + lookup. ``levels``: stereo
    ``(f2,)`` with ``num_levels`` (``prepared``: ``(f2, buffer)``, ``corr_lookup_fused_levels``'
    buffer last), flow the pooled target levels."""
    check_channels(f1)
    coords = coords.to(rt.acc_dtype(f1.dtype))  # positions in the accumulator dtype (float32 for half)
    k = rt.kernels("corr_lookup_fused")
    b, c, h, w = f1.shape
    per = (2 * radius + 1) if mode == "stereo" else (2 * radius + 1) ** 2
    levels, given = _split_prepared(levels, prepared)
    nl_all = launcher_levels(levels, num_levels, mode)
    out = torch.empty((b, nl_all * per, h, w), device=f1.device, dtype=f1.dtype)
    if mode == "stereo":  # one pass: dots and interpolation in registers, no D buffer
        args = [rt.arr(f1), rt.arr(coords), rt.arr(levels[0]), rt.arr(out), radius]
        scales = [rt.acc(f1.dtype, 1.0), rt.acc(f1.dtype, 1.0 / math.sqrt(c))]
        kt = rt.kernels("corr_lookup_fused_tile")
        kernel = stereo_forward_kernel(radius, nl_all, levels[0].shape[3], k, kt)
        if kernel in ("gather", "taps"):
            _stereo_gather(f1, coords, levels[0], out, radius, nl_all, scales, parts=kernel == "taps", given=given)
        elif kernel == "window":
            _stereo_window(f1, coords, levels[0], out, radius, nl_all, scales, given=given)
        elif kernel == "rows":
            strip = rows_strip(rt.tiled_block_dim(f1.device), nl_all)
            rt.launch_tiled(kt.stereo_lookup_rows, (b, h, -(-w // strip)), [*args, nl_all, strip, *scales], f1.device)
        else:
            rt.launch(k.stereo_lookup_pooled, (b, nl_all * ((per + 3) // 4), h, w), [*args, *scales], f1.device)
        return out
    dots = _flow_dots(f1, coords, levels, radius)
    rt.launch(k.flow_interp, out.shape, [rt.arr(coords), rt.arr(dots), rt.arr(out), radius, rt.acc(f1.dtype, 1.0)],
              f1.device)
    return out


def _split_prepared(levels: tuple[torch.Tensor, ...], prepared: bool) -> tuple[tuple[torch.Tensor, ...],
                                                                              torch.Tensor | None]:
    """``(levels, buffer)``: with ``prepared`` the last input is ``corr_lookup_fused_levels``' buffer."""
    if not prepared:
        return levels, None
    if len(levels) != 2:
        raise ValueError(f"prepared stereo levels are (f2, buffer), got {len(levels)} target tensors")
    return levels[:1], levels[1]


def backward(grad: torch.Tensor, f1: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor,
             needs_grad: tuple[bool, ...], radius: int, mode: str,
             num_levels: int | None = None, prepared: bool = False) -> tuple[torch.Tensor | None, ...]:
    """Stereo ``(g_f1, None, g_f2)`` (``prepared``: and ``None`` for the buffer, which takes no
    gradient: ``g_f2`` is complete without it); flow ``(g_f1, None, g_f2_0, g_f2_1, ...)``."""
    levels, given = _split_prepared(levels, prepared)
    grads = _backward(grad, f1, coords, *levels, needs_grad=needs_grad[:2 + len(levels)], radius=radius,
                      mode=mode, num_levels=num_levels, given=given)
    return (*grads, None) if prepared else grads


def _backward(grad: torch.Tensor, f1: torch.Tensor, coords: torch.Tensor, *levels: torch.Tensor,
              needs_grad: tuple[bool, ...], radius: int, mode: str, num_levels: int | None,
              given: torch.Tensor | None = None) -> tuple[torch.Tensor | None, ...]:
    """:func:`backward` on the target levels; ``given``: the prepared buffer, read where it holds
    the packed levels the levels backward reads (``g_f1``)."""
    coords = coords.to(rt.acc_dtype(f1.dtype))  # positions in the accumulator dtype (float32 for half)
    k = rt.kernels("corr_lookup_fused")
    b, c, h, w = f1.shape
    taps = _taps(radius, mode)
    acc_dt = rt.acc_dtype(f1.dtype)
    nl_all = launcher_levels(levels, num_levels, mode)
    gdots = torch.empty((b, nl_all * taps, h, w), device=f1.device, dtype=acc_dt)
    kernel = k.stereo_interp_bwd if mode == "stereo" else k.flow_interp_bwd
    # gD carries the 1/sqrt(C) of D = <f1, f2> / sqrt(C) (applied inside the kernel).
    rt.launch(kernel, gdots.shape, [rt.arr(coords), rt.arr(grad), rt.arr(gdots), radius, rt.acc(f1.dtype, 1.0),
                                    rt.acc(f1.dtype, 1.0 / math.sqrt(c))], f1.device)
    if mode == "stereo":
        f2 = levels[0]
        args = [rt.arr(f1), rt.arr(coords), rt.arr(gdots), rt.arr(f2)]
        kt = rt.kernels("corr_lookup_fused_tile")
        kernel = stereo_backward_kernel(radius, nl_all, f2.shape[3], kt)
        if kernel == "matrix":
            return _stereo_matrix_backward(gdots, f1, coords, f2, radius=radius, num_levels=nl_all,
                                           needs_grad=needs_grad)
        if kernel in ("chunks", "levels", "gather"):  # g_f1 gathered (levels, chunks: g_f2's level sums too)
            add_f2 = kernel in ("chunks", "levels") and needs_grad[2]
            gf1_out = g2_out = None
            if needs_grad[0] or add_f2:
                gf1_out = torch.empty_like(f1) if needs_grad[0] else None
                # g_f2 per level (levels 0 .. side by side), zeroed for the atomics; placeholders where unused
                gl = torch.zeros((b, c, h, sum(f2.shape[3] >> l for l in range(nl_all))) if add_f2 else (1, 1, 1, 1),
                                 device=f1.device, dtype=acc_dt)
                pooled = _packed_levels(f2, nl_all, given) if needs_grad[0] else gl
                grad_kernel, shape = ((k.stereo_grad_chunks, (b, -(-c // k.GCPT), h, w)) if kernel == "chunks"
                                      else (k.stereo_grad_levels, f1.shape))
                rt.launch(grad_kernel, shape,
                          [rt.arr(gdots), rt.arr(coords), rt.arr(f1), rt.arr(f2), rt.arr(pooled),
                           rt.arr(gf1_out if gf1_out is not None else f1[:1, :1, :1, :1]), rt.arr(gl), radius, nl_all,
                           int(needs_grad[0]), int(add_f2), rt.acc(f1.dtype, 1.0)], f1.device)
                if add_f2:
                    g2_out = torch.empty_like(f2)  # every position written once, in the I/O dtype
                    rt.launch(k.stereo_unpool_grad, f2.shape, [rt.arr(gl), rt.arr(g2_out), nl_all,
                                                               rt.acc(f1.dtype, 1.0)], f1.device)
            if kernel == "gather" and needs_grad[2]:
                g2_out = torch.empty_like(f2)  # every position written once, in the I/O dtype
                rt.launch_tiled(kt.stereo_grad_f2_rows, (b, h, -(-c // kt.GCH)),
                                [rt.arr(f1), rt.arr(coords), rt.arr(gdots), rt.arr(g2_out), radius, nl_all,
                                 rt.acc(f1.dtype, 1.0)], f1.device)
            return gf1_out, None, g2_out
        gf1 = torch.empty_like(f1)
        if kernel == "strips":  # coefficients once per pixel, no atomics
            g2p = torch.empty(f2.shape, device=f1.device, dtype=acc_dt)  # each block zeroes its row
            rt.launch_tiled(kt.stereo_grad_strips, (b, h, -(-c // STRIPS_CHANNELS)),
                            [*args, rt.arr(g2p), rt.arr(gf1), radius, nl_all, STRIPS_CHANNELS, rt.acc(f1.dtype, 1.0)],
                            f1.device)
            g2p = g2p.to(f1.dtype) if g2p.dtype != f1.dtype else g2p
        elif kernel == "rows":  # a block per target row, g_f2 stored once in the I/O dtype
            g2p = torch.empty_like(f2)
            rt.launch_tiled(kt.grad_rows, (b, c, h),
                            [*args, rt.arr(g2p), rt.arr(gf1), radius, nl_all, rt.acc(f1.dtype, 1.0)], f1.device)
        elif kernel == "atomic":  # wider rows: global atomics into an accumulator-dtype buffer
            g2p = torch.zeros(f2.shape, device=f1.device, dtype=acc_dt)
            rt.launch(k.grad_pooled, f1.shape, [*args, rt.arr(g2p), rt.arr(gf1), radius, nl_all,
                                                rt.acc(f1.dtype, 1.0)], f1.device)
            g2p = g2p.to(f1.dtype) if g2p.dtype != f1.dtype else g2p
        else:
            raise ValueError(f"unknown stereo backward kernel {kernel!r}")
        return gf1 if needs_grad[0] else None, None, g2p if needs_grad[2] else None
    gf1 = torch.empty_like(f1)
    # one buffer per level: outputs of a custom op may not alias each other
    g2 = [torch.zeros(v.shape, device=v.device, dtype=acc_dt) for v in levels]
    for l0, group in _groups(levels):
        nl = min(_GROUP, len(levels) - l0)
        gg = g2[l0:l0 + _GROUP]
        gg = gg + [gg[0]] * (_GROUP - len(gg))
        rt.launch(k.grad, f1.shape,
                  [rt.arr(f1), rt.arr(coords), rt.arr(gdots), *[rt.arr(v) for v in group], *[rt.arr(v) for v in gg],
                   rt.arr(gf1), radius, l0, nl, int(l0 > 0), rt.acc(f1.dtype, 2.0 ** -l0)],
                  f1.device)
    g2_out = [g.to(f1.dtype) if g.dtype != f1.dtype else g for g in g2]
    return (gf1 if needs_grad[0] else None, None,
            *[g if n else None for g, n in zip(g2_out, needs_grad[2:])])
