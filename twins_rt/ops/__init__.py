"""The four TwInS hot operations, each with a torch reference and Warp / OpenCL kernels.

Contract: ``../shared/spec/ops.md``. Every public function takes ``backend=None``
(auto: ``TWINS_RT_BACKEND``, else the fastest for the device, else ``"torch"``) or an
explicit ``"torch" | "warp" | "opencl"``. ``REFERENCES`` maps each op to its pure-PyTorch
ground truth with the same signature.
"""

from twins_rt.ops._registry import BACKENDS, OPS, BackendError, backend_report, op_backends, select_backend
from twins_rt.ops.corr_lookup import corr_lookup
from twins_rt.ops.corr_lookup import reference as _lookup_ref
from twins_rt.ops.corr_lookup_fused import corr_lookup_fused
from twins_rt.ops.corr_lookup_fused import reference as _fused_ref
from twins_rt.ops.corr_pyramid import corr_pyramid
from twins_rt.ops.corr_volume import corr_volume
from twins_rt.ops.corr_volume import reference as _volume_ref
from twins_rt.ops.linear_attention import linear_attention
from twins_rt.ops.linear_attention import reference as _la_ref
from twins_rt.ops.pairwise_sqdiff import pairwise_sqdiff
from twins_rt.ops.pairwise_sqdiff import reference as _pw_ref
from twins_rt.ops.pairwise_sqdiff_linear import pairwise_sqdiff_linear
from twins_rt.ops.pairwise_sqdiff_linear import reference as _pwl_ref

REFERENCES = {
    "corr_volume": _volume_ref.corr_volume,
    "corr_lookup": _lookup_ref.corr_lookup,
    "corr_lookup_fused": _fused_ref.corr_lookup_fused,
    "linear_attention": _la_ref.linear_attention,
    "pairwise_sqdiff": _pw_ref.pairwise_sqdiff,
    "pairwise_sqdiff_linear": _pwl_ref.pairwise_sqdiff_linear,
}

__all__ = [
    "BACKENDS", "OPS", "REFERENCES", "BackendError", "backend_report", "op_backends", "select_backend",
    "corr_volume", "corr_pyramid", "corr_lookup", "corr_lookup_fused", "linear_attention",
    "pairwise_sqdiff", "pairwise_sqdiff_linear",
]
