"""Linear attention: ``linear_attention(q, k, v, *, eps=1e-6, backend=None)``.

See ``../shared/spec/ops.md`` section 5. Kernel backends see 3-D ``(B', N, D)`` inputs:
a heads dimension is folded into the batch before the launch and unfolded after.
"""

from __future__ import annotations

import torch

from twins_rt.ops import _checks
from twins_rt.ops._wiring import KernelCall, dispatch
from twins_rt.ops.linear_attention import reference


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, *, eps: float = 1e-6,
                     backend: str | None = None) -> torch.Tensor:
    """Non-causal linear attention with ``phi(x) = elu(x) + 1``.

    Args:
        q: ``(B, N, D)`` or ``(B, H, N, D)`` queries.
        k: ``(B, M, D)`` / ``(B, H, M, D)`` keys; ``v``: ``(B, M, E)`` / ``(B, H, M, E)``.
        eps: added to the normaliser, ``> 0``.

    Returns ``(B, N, E)`` (or ``(B, H, N, E)``); gradients flow to ``q``, ``k`` and ``v``.
    The Warp backend saves the output for its backward (as ``torch.sigmoid`` or ``torch.exp``
    do): modifying it in place before ``backward`` raises autograd's in-place error there.
    """
    _checks.tensor("q", q, ndim=(3, 4))
    _checks.tensor("k", k, ndim=q.dim())
    _checks.tensor("v", v, ndim=q.dim())
    _checks.same(("q", "k", "v"), (q, k, v), shape=False)
    batch = q.shape[:-2]
    if k.shape[:-2] != batch or v.shape[:-2] != batch:
        raise ValueError(f"q, k and v must share the leading (batch[, heads]) dimensions {tuple(batch)}, "
                         f"got k {tuple(k.shape)} and v {tuple(v.shape)}")
    if k.shape[-1] != q.shape[-1]:
        raise ValueError(f"k must have the feature size D = {q.shape[-1]} of q, got shape {tuple(k.shape)}")
    if v.shape[-2] != k.shape[-2]:
        raise ValueError(f"v must have the length M = {k.shape[-2]} of k, got shape {tuple(v.shape)}")
    if not isinstance(eps, (int, float)) or isinstance(eps, bool) or not eps > 0:
        raise ValueError(f"eps must be a positive float, got {eps!r}")
    n, d, m, e = q.shape[-2], q.shape[-1], k.shape[-2], v.shape[-1]
    bh = batch.numel()

    def kernel(_backend: str) -> KernelCall | torch.Tensor:
        if bh == 0 or n == 0 or m == 0:  # nothing to launch: the reference handles empty inputs exactly
            return reference.linear_attention(q, k, v, eps=eps)
        return KernelCall((q.reshape(bh, n, d), k.reshape(bh, m, d), v.reshape(bh, m, e)), dict(eps=float(eps)),
                          post=lambda out: out.reshape(*batch, n, e))

    return dispatch("linear_attention", backend, device=q.device, dtype=q.dtype, features=dict(n=n, m=m, d=d, e=e),
                    reference=lambda: reference.linear_attention(q, k, v, eps=eps), kernel=kernel)
