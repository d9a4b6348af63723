"""CUDA's autocast dtype policy, emulated on CPU tensors.

Why: CUDA autocast and CPU autocast follow different op lists. Under CUDA autocast
``group_norm``, ``layer_norm``, ``rms_norm``, ``softmax``, ``sum``, ``exp``, ``pow`` and the
``upsample_*`` ops run in float32 and return float32; under CPU autocast they keep the
half-precision dtype of their input. So a model can pass every CPU test under autocast
and fail on the GPU at the first op that mixes the two (``torch.lerp(h, q, z)`` with a
float32 ``h`` from GroupNorm and a half ``q`` did exactly that). Inside
:func:`emulate_cuda_autocast`, ``torch.autocast("cpu", dtype=...)`` follows CUDA's lists
instead, so the CPU suite sees the dtypes the GPU will see, forward and backward.

How: a ``torch.library.Library("aten", "IMPL")`` registers, at the ``AutocastCPU``
dispatch key, one kernel per op of CUDA's lists (``_LOWER``, ``_FP32``,
``_FP32_SET_OPT_DTYPE``, ``_PROMOTE``, copied from ``ATen/autocast_mode.h``:
``tests/test_autocast_policy.py`` checks them against the installed header when torch
ships it) and, for every op CPU autocast handles that CUDA's lists do not name, a
pass-through kernel (CUDA's fallthrough: no cast, autocast stays on for nested ops). The
kernels follow ``autocast_mode.cpp``: a tensor is cast when it is floating point and not
float64 ("eligible"); the casting policies call the op with autocast excluded; the library
is destroyed on exit, which restores CPU autocast's own kernels.

Decisions:

- The lower-precision dtype is CPU autocast's (``torch.autocast("cpu", dtype=...)``):
  bfloat16 runs everywhere on the CPU; float16 works for most ops in recent torch.
- CUDA's weight-cast cache and its "banned" ops (``binary_cross_entropy``) are not
  emulated: neither changes a dtype that reaches the next op.
- ``norm.Scalar`` / ``norm.ScalarOpt_dim`` (CUDA's ``fp32_append_dtype``) are emulated
  with ``dtype=float32`` as CUDA does.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from typing import Any

import torch

_KEY = "AutocastCPU"

# ATen/autocast_mode.h (torch 2.14): AT_FORALL_LOWER_PRECISION_FP etc. as "name" or "name.overload"
_LOWER = (
    "_convolution.deprecated", "_convolution", "conv1d", "conv2d", "conv3d", "conv_tbc", "conv_transpose1d",
    "conv_transpose2d.input", "conv_transpose3d.input", "convolution", "prelu", "addmm", "addmv", "addr",
    "matmul", "einsum", "mm", "mv", "linalg_vecdot", "linear", "addbmm", "baddbmm", "bmm", "chain_matmul",
    "linalg_multi_dot", "_thnn_fused_lstm_cell", "_thnn_fused_gru_cell", "lstm_cell", "gru_cell",
    "rnn_tanh_cell", "rnn_relu_cell", "_scaled_dot_product_flash_attention", "scaled_dot_product_attention",
)
_FP32 = (
    "acos", "asin", "cosh", "erfinv", "exp", "expm1", "log", "log10", "log2", "log1p", "reciprocal", "rsqrt",
    "sinh", "tan", "pow.Tensor_Scalar", "pow.Tensor_Tensor", "pow.Scalar", "softplus", "layer_norm",
    "native_layer_norm", "rms_norm", "group_norm", "frobenius_norm.dim", "nuclear_norm", "nuclear_norm.dim",
    "cosine_similarity", "poisson_nll_loss", "cosine_embedding_loss", "nll_loss", "nll_loss2d",
    "hinge_embedding_loss", "kl_div", "l1_loss", "smooth_l1_loss", "huber_loss", "mse_loss",
    "margin_ranking_loss", "multilabel_margin_loss", "soft_margin_loss", "triplet_margin_loss",
    "multi_margin_loss", "binary_cross_entropy_with_logits", "dist", "pdist", "cdist", "renorm", "logsumexp",
    "upsample_nearest1d", "_upsample_nearest_exact1d", "upsample_nearest2d", "_upsample_nearest_exact2d",
    "upsample_nearest3d", "_upsample_nearest_exact3d", "upsample_linear1d", "upsample_bilinear2d",
    "_upsample_bilinear2d_aa", "upsample_trilinear3d", "upsample_bicubic2d", "_upsample_bicubic2d_aa",
)
_FP32_SET_OPT_DTYPE = (
    "prod", "prod.dim_int", "softmax.int", "log_softmax.int", "cumprod", "cumsum", "linalg_vector_norm",
    "linalg_matrix_norm", "linalg_matrix_norm.str_ord", "sum", "sum.dim_IntList",
)
_FP32_APPEND_DTYPE = ("norm.Scalar", "norm.ScalarOpt_dim")
_PROMOTE = ("addcdiv", "addcmul", "atan2", "bilinear", "cross", "dot", "vdot", "grid_sampler", "index_put",
            "tensordot", "scatter_add")

POLICY_LISTS = {"lower_precision_fp": _LOWER, "fp32": _FP32, "fp32_set_opt_dtype": _FP32_SET_OPT_DTYPE,
                "promote": _PROMOTE}


def _eligible(t: object) -> bool:
    return isinstance(t, torch.Tensor) and t.is_floating_point() and t.dtype != torch.float64


def _cast(value: Any, dtype: torch.dtype) -> Any:
    if _eligible(value):
        return value.to(dtype) if value.dtype != dtype else value
    if isinstance(value, (list, tuple)):
        return type(value)(_cast(v, dtype) for v in value)
    return value


def _tensors(values: Any) -> Iterator[torch.Tensor]:
    for v in values:
        if isinstance(v, torch.Tensor):
            yield v
        elif isinstance(v, (list, tuple)):
            yield from _tensors(v)


def _overload(qualified: str) -> torch._ops.OpOverload:
    name, _, overload = qualified.partition(".")
    return getattr(getattr(torch.ops.aten, name), overload or "default")


def _excluded():
    return torch._C._ExcludeDispatchKeyGuard(torch._C.DispatchKeySet(torch._C.DispatchKey.AutocastCPU))


def _kernel(policy: str, op: torch._ops.OpOverload):
    dtype_index = next((i for i, a in enumerate(op._schema.arguments) if a.name == "dtype"), None)

    def lower(*args, **kwargs):
        low = torch.get_autocast_dtype("cpu")
        with _excluded():
            return op(*_cast(args, low), **{k: _cast(v, low) for k, v in kwargs.items()})

    def fp32(*args, **kwargs):
        with _excluded():
            return op(*_cast(args, torch.float32), **{k: _cast(v, torch.float32) for k, v in kwargs.items()})

    def set_opt_dtype(*args, **kwargs):
        with _excluded():
            if args and _eligible(args[0]):
                if dtype_index is not None and dtype_index < len(args):
                    if args[dtype_index] is None:
                        args = args[:dtype_index] + (torch.float32,) + args[dtype_index + 1:]
                elif kwargs.get("dtype") is None:
                    kwargs = {**kwargs, "dtype": torch.float32}
            return op(*args, **kwargs)

    def append_dtype(*args, **kwargs):
        with _excluded():
            if not (args and _eligible(args[0])):
                return op(*args, **kwargs)
            if op is torch.ops.aten.norm.Scalar:  # norm(x, p) -> norm(x, p, dtype=float32)
                x, p = (list(args) + [kwargs.get("p", 2)])[:2]
                return torch.ops.aten.norm.ScalarOpt_dtype(x, p, dtype=torch.float32)
            x, p, dim = args[:3]  # norm.ScalarOpt_dim(x, p, dim, keepdim)
            keepdim = args[3] if len(args) > 3 else kwargs.get("keepdim", False)
            return torch.ops.aten.norm.ScalarOpt_dim_dtype(x, p, dim, keepdim, dtype=torch.float32)

    def promote(*args, **kwargs):
        widest = torch.get_autocast_dtype("cpu")
        for t in _tensors(list(args) + list(kwargs.values())):
            if _eligible(t):
                widest = torch.promote_types(widest, t.dtype)
        with _excluded():
            return op(*_cast(args, widest), **{k: _cast(v, widest) for k, v in kwargs.items()})

    kernels = {"lower_precision_fp": lower, "fp32": fp32, "fp32_set_opt_dtype": set_opt_dtype,
               "fp32_append_dtype": append_dtype, "promote": promote}
    if policy not in kernels:
        raise ValueError(f"policy must be one of {sorted(kernels)}, got {policy!r}")
    return kernels[policy]


def _passthrough(op: torch._ops.OpOverload):
    def kernel(*args, **kwargs):
        # CUDA's fallthrough: no cast. Decision: ops nested inside run with autocast
        # excluded (a true fallthrough keeps it on). The ops CPU autocast handles and CUDA's
        # lists do not name are leaf kernels (cat, stack, padding, linalg, fft, pooling),
        # except _native_multi_head_attention, whose fast path is off under autocast anyway.
        with _excluded():
            return op(*args, **kwargs)

    return kernel


def cuda_policy() -> dict[str, str]:
    """``{"aten-op[.overload]": policy}`` of CUDA autocast (the lists above)."""
    table = {name: policy for policy, names in POLICY_LISTS.items() for name in names}
    table.update({name: "fp32_append_dtype" for name in _FP32_APPEND_DTYPE})
    return table


def _cpu_autocast_ops() -> list[str]:
    """Ops that CPU autocast handles itself (kernels registered at ``AutocastCPU``)."""
    return sorted(n.removeprefix("aten::") for n in torch._C._dispatch_get_all_op_names()
                  if n.startswith("aten::") and torch._C._dispatch_has_kernel_for_dispatch_key(n, _KEY))


@contextlib.contextmanager
def emulate_cuda_autocast() -> Iterator[dict[str, str]]:
    """Within the block, CPU autocast follows CUDA autocast's op lists (see module docstring).

    Enter it, then ``torch.autocast("cpu", dtype=torch.bfloat16)`` (or float16) as the code
    under test would enter CUDA autocast. Yields the table of emulated policies (op ->
    policy; ``"passthrough"`` for ops CPU autocast casts and CUDA does not). Not
    thread-safe: the registrations are process-wide while the block runs.
    """
    table = cuda_policy()
    for name in _cpu_autocast_ops():
        table.setdefault(name, "passthrough")
    lib = torch.library.Library("aten", "IMPL")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*Overriding a previously registered kernel.*")
            warnings.filterwarnings("ignore", message=".*Warning only once for all operators.*")
            for name, policy in table.items():
                try:
                    op = _overload(name)
                except AttributeError:  # an op this torch build lacks: nothing can call it
                    table[name] = "absent"
                    continue
                kernel = _passthrough(op) if policy == "passthrough" else _kernel(policy, op)
                lib.impl(name, kernel, _KEY)
        yield table
    finally:
        lib._destroy()
