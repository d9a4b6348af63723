"""Autograd wiring shared by every kernel backend.

A backend's launcher module for an op exposes plain functions over torch tensors
(contiguous, detached, on one device):

``forward(*inputs, **params) -> Tensor``
    ``inputs`` are tensors (or ``None`` for an absent optional input such as a bias).
``backward(grad_out, *inputs, needs_grad, **params) -> tuple[Tensor | None, ...]``
    one gradient per input, ``None`` where an input takes none or ``needs_grad`` is False.
``unsupported(*, device, dtype, **params) -> list[str]`` (optional)
    input-specific limits, read by the registry before dispatch.

:func:`apply_kernel` wraps such a module in one ``torch.autograd.Function``. Tensors are
detached before they reach a kernel (``wp.from_torch`` on a tensor that requires grad
forces a device-wide sync) and made contiguous, so strided and channels-last inputs give
the same results as contiguous ones. Double backward is not supported (``once_differentiable``).
"""

from __future__ import annotations

from types import ModuleType

import torch
from torch.autograd.function import once_differentiable


def _prep(t: torch.Tensor | None) -> torch.Tensor | None:
    return None if t is None else t.detach().contiguous()


class _KernelFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, impl: ModuleType, op: str, params: dict, *inputs: torch.Tensor | None) -> torch.Tensor:
        prepared = tuple(_prep(t) for t in inputs)
        ctx.impl, ctx.op, ctx.params = impl, op, params
        ctx.save_for_backward(*prepared)
        return impl.forward(*prepared, **params)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):
        inputs = ctx.saved_tensors
        needs = tuple(ctx.needs_input_grad[3:])
        grads = ctx.impl.backward(grad_out.contiguous(), *inputs, needs_grad=needs, **ctx.params)
        if len(grads) != len(inputs):
            raise RuntimeError(f"{ctx.impl.__name__}.backward returned {len(grads)} gradients "
                               f"for {len(inputs)} inputs of {ctx.op}")
        return (None, None, None) + tuple(g if n else None for g, n in zip(grads, needs))


def apply_kernel(impl: ModuleType, op: str, inputs: tuple[torch.Tensor | None, ...], **params) -> torch.Tensor:
    """Run ``impl.forward`` on ``inputs`` with autograd through ``impl.backward``."""
    return _KernelFunction.apply(impl, op, params, *inputs)
