"""Pure-PyTorch reference of the fused pairwise differences + 1x1 convolution."""

from twins_rt.ops.pairwise_sqdiff.reference import pairwise_sqdiff_linear

__all__ = ["pairwise_sqdiff_linear"]
