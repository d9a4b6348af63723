"""Numerics settings shared by the correctness matrix and the fp32 reference engine."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def strict_fp32() -> Iterator[None]:
    """No TF32 in cuBLAS / cuDNN inside the block (cuDNN convolutions default to TF32, which
    put the conv1x1 of the pairwise reference 3e-4 away from float32 on an H100)."""
    # the two flags alone, saved and restored: ``cudnn.flags(...)`` would also reset every cuDNN
    # setting not passed to it (benchmark_limit, ...)
    cudnn, matmul = torch.backends.cudnn, torch.backends.cuda.matmul
    saved = matmul.allow_tf32, cudnn.allow_tf32
    matmul.allow_tf32 = cudnn.allow_tf32 = False
    try:
        yield
    finally:
        matmul.allow_tf32, cudnn.allow_tf32 = saved
