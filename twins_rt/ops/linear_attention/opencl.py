"""OpenCL launchers of linear attention (kernels: ``kernels/opencl/linear_attention.cl``).

Inputs are 3-D (heads folded into the batch by the op): ``q (B, N, D)``, ``k (B, M, D)``,
``v (B, M, E)``. The state ``[S | z]`` is one ``(B, D, E+1)`` tensor, column ``E`` holding
``z``. Kernels (all 1-D, work-group 64, no atomics):

- ``la_phi``: ``phi`` of ``q`` / ``k`` once per call (scratch), so no kernel re-evaluates ``exp``;
- ``la_state``: one work-item per (chunk, b, d, e') sums a chunk of rows; with more than
  one chunk the partials are summed by ``sum_chunks`` in fixed order (deterministic);
- ``la_apply``: one work-item per output element (forward: normalised; ``gv``: not);
- ``la_rowstats``: per query row ``a = 1/den`` and ``c = -<g, out>/den``;
- ``la_grad_x``: per element of ``q`` / ``k``, times ``phi'``.

The backward recomputes the state (the wiring saves inputs only) and never forms an
``N x M`` matrix. ``phi(x) = x + 1`` for ``x > 0``, ``exp(x)`` otherwise (= ``elu + 1``).
"""

from __future__ import annotations

import torch

from twins_rt.ops import _opencl_runtime as rt

_PROGRAM = "linear_attention"
#: rows per chunk of the state reduction (B*D*(E+1) work-items per chunk)
_ROWS_PER_CHUNK = 512


def _state(launch: rt.Launch, x, y, rs, ex, *, b: int, r: int, d: int, e: int) -> object:
    """``[px^T (y*rs) | px^T ex]`` (``px = phi(x)``) as a ``(B, D, E+1)`` scratch buffer."""
    chunks = max(1, -(-r // _ROWS_PER_CHUNK))
    per = -(-r // chunks) if r else 1
    numel = b * d * (e + 1)
    out = launch.scratch(numel)
    if chunks == 1:
        launch.run_1d("la_state", numel, x, y, rs, ex, out, b, r, d, e, 1, max(per, 1))
    else:
        partial = launch.scratch(chunks * numel)
        launch.run_1d("la_state", chunks * numel, x, y, rs, ex, partial, b, r, d, e, chunks, per)
        launch.run_1d("sum_chunks", numel, partial, out, numel, chunks)
    return out


def _phi(launch: rt.Launch, x, numel: int) -> object:
    out = launch.scratch(numel)
    launch.run_1d("la_phi", numel, x, out, numel)
    return out


def forward(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, eps: float) -> torch.Tensor:
    """``(B,N,D), (B,M,D), (B,M,E) -> (B,N,E)``."""
    b, n, d = q.shape
    m, e = k.shape[1], v.shape[2]
    launch = rt.Launch(q.device, q.dtype, _PROGRAM)
    qb, kb, vb = launch.input(q), launch.input(k), launch.input(v)
    out = launch.output((b, n, e))
    pq, pk = _phi(launch, qb, q.numel()), _phi(launch, kb, k.numel())
    tz = _state(launch, pk, vb, None, None, b=b, r=m, d=d, e=e)
    launch.run_1d("la_apply", b * n * e, pq, tz, out, b, n, d, e, 1, float(eps))
    launch.finish()
    return out.tensor


def backward(grad: torch.Tensor, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *,
             needs_grad: tuple[bool, ...], eps: float) -> tuple[torch.Tensor | None, ...]:
    """-> ``(gq, gk, gv)`` (``None`` where not needed)."""
    b, n, d = q.shape
    m, e = k.shape[1], v.shape[2]
    launch = rt.Launch(q.device, q.dtype, _PROGRAM)
    qb, kb, vb, gb = launch.input(q), launch.input(k), launch.input(v), launch.input(grad)
    pq, pk = _phi(launch, qb, q.numel()), _phi(launch, kb, k.numel())
    tz = _state(launch, pk, vb, None, None, b=b, r=m, d=d, e=e)
    a, c = launch.scratch(b * n), launch.scratch(b * n)
    launch.run_1d("la_rowstats", b * n, pq, tz, gb, a, c, b, n, d, e, float(eps))
    gq = gk = gv = None
    if needs_grad[0]:
        gq = launch.output(tuple(q.shape))
        launch.run_1d("la_grad_x", q.numel(), qb, gb, a, c, tz, gq, b, n, d, e)
    if needs_grad[1] or needs_grad[2]:
        gtz = _state(launch, pq, gb, a, c, b=b, r=n, d=d, e=e)
        if needs_grad[1]:
            gk = launch.output(tuple(k.shape))
            launch.run_1d("la_grad_x", k.numel(), kb, vb, None, None, gtz, gk, b, m, d, e)
        if needs_grad[2]:
            gv = launch.output(tuple(v.shape))
            launch.run_1d("la_apply", v.numel(), pk, gtz, gv, b, m, d, e, 0, float(eps))
    launch.finish()
    return tuple(None if o is None else o.tensor for o in (gq, gk, gv))


def unsupported(*, device: torch.device, dtype: torch.dtype, n: int, m: int, d: int, e: int) -> list[str]:
    """No input-specific limits beyond the device's (work-group of 64)."""
    return rt.device_reasons(device, dtype)
