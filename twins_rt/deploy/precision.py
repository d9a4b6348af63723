"""Half-precision weights for autocast inference, cast once instead of at every call.

Under autocast every convolution / linear layer casts its float32 weight and bias to half
precision when it runs. With the autocast weight cache that is once per forward; inside a
CUDA-graph capture the cache is off (a cached cast would be freed after the capture), so
the graph replays one cast per layer call: about 440 of the ~1,470 dtype copies of a Tiny
forward on the H100 (``benchmarks/profiler_breakdown.py``). :func:`precast_weights` stores
those parameters in the autocast dtype up front. The result is bit-identical to plain
autocast, which casts the same tensors to the same dtype (``tests/test_precision.py``).

Decisions:

- Only the parameters of layers whose op is on CUDA autocast's lower-precision list are
  cast: ``Conv*d``, ``ConvTranspose*d``, ``Linear`` and ``MultiheadAttention``'s input
  projection. Normalisation weights stay float32 (their ops run in float32 under autocast,
  a half weight would only be cast back), as do layer-scale and positional parameters.
- A module with ``keep_fp32 = True`` keeps its whole subtree in float32: it runs with
  autocast disabled (the uncertainty head).
- Inference only: training keeps float32 master weights for the optimiser.
"""

from __future__ import annotations

import torch
from torch import nn

_LOWER_PRECISION_LAYERS = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d,
                           nn.ConvTranspose3d, nn.Linear)
_MHA_PARAMS = ("in_proj_weight", "in_proj_bias", "q_proj_weight", "k_proj_weight", "v_proj_weight",
               "bias_k", "bias_v")


def _layers(module: nn.Module):
    if getattr(module, "keep_fp32", False):
        return
    yield module
    for child in module.children():
        yield from _layers(child)


def precast_weights(model: nn.Module, dtype: torch.dtype) -> int:
    """Cast the lower-precision layers' parameters of ``model`` to ``dtype`` in place.

    Returns the number of tensors cast. ``dtype`` must be float16 or bfloat16.
    """
    if dtype not in (torch.float16, torch.bfloat16):
        raise ValueError(f"dtype must be torch.float16 or torch.bfloat16, got {dtype}")
    count = 0
    for layer in _layers(model):
        if isinstance(layer, _LOWER_PRECISION_LAYERS):
            names = [n for n, _ in layer.named_parameters(recurse=False)]
        elif isinstance(layer, nn.MultiheadAttention):
            names = [n for n in _MHA_PARAMS if getattr(layer, n, None) is not None]
        else:
            continue
        for name in names:
            p = getattr(layer, name)
            if p.is_floating_point() and p.dtype != dtype:
                p.data = p.data.to(dtype)
                count += 1
    return count
