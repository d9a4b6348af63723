"""Numerics settings shared by the correctness matrix and the fp32 reference engine."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


@contextlib.contextmanager
def strict_fp32() -> Iterator[None]:
    """No TF32 in cuBLAS / cuDNN inside the block (cuDNN convolutions default to TF32, which
    put the conv1x1 of the pairwise reference 3e-4 away from float32 on an H100)."""
    cudnn, matmul = torch.backends.cudnn, torch.backends.cuda.matmul
    saved = matmul.allow_tf32
    matmul.allow_tf32 = False
    try:
        with cudnn.flags(enabled=cudnn.enabled, benchmark=cudnn.benchmark, deterministic=cudnn.deterministic,
                         allow_tf32=False):
            yield
    finally:
        matmul.allow_tf32 = saved
