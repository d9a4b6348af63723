"""The runtime's ops: the contract's six (the TwInS hot operations) and its own (deformable
sampling, the depthwise convolution), each with a torch reference and Warp kernels (OpenCL kernels for the six).

Contract: ``../shared/spec/ops.md``. Every public function takes ``backend=None``
(auto: ``TWINS_RT_BACKEND``, else the fastest for the device, else ``"torch"``) or an
explicit ``"torch" | "warp" | "opencl"``. ``REFERENCES`` maps each op to its pure-PyTorch
ground truth with the same signature.

Each op is a folder ``twins_rt/ops/<op>/`` that registers one
:class:`~twins_rt.ops._spec.OpSpec`; ``OPS`` and ``REFERENCES`` are views of the registered
specs. The contract's ops are imported below in the contract's order (the order of every
table); any other op folder is found and imported by :func:`_import_op_folders`, and its
public function exported under its name (``docs/adding-an-op.md``).
"""

import importlib
import pkgutil

from twins_rt.ops import _spec
from twins_rt.ops._registry import BACKENDS, OPS, BackendError, backend_report, op_backends, select_backend
from twins_rt.ops.corr_volume import corr_volume
from twins_rt.ops.corr_lookup import corr_lookup
from twins_rt.ops.corr_lookup_fused import corr_lookup_fused, corr_lookup_fused_levels
from twins_rt.ops.corr_pyramid import corr_pyramid
from twins_rt.ops.linear_attention import linear_attention
from twins_rt.ops.pairwise_sqdiff import pairwise_sqdiff
from twins_rt.ops.pairwise_sqdiff_linear import pairwise_sqdiff_linear

REFERENCES = _spec.table_view(lambda s: s.reference)

__all__ = [
    "BACKENDS", "OPS", "REFERENCES", "BackendError", "backend_report", "op_backends", "select_backend",
    "corr_volume", "corr_pyramid", "corr_lookup", "corr_lookup_fused", "corr_lookup_fused_levels", "linear_attention",
    "pairwise_sqdiff", "pairwise_sqdiff_linear",
]


def _import_op_folders() -> list[str]:
    """Import every op folder on this package's path not imported yet (sorted by name) and
    export the public function of each spec it registers; returns the new ops' names."""
    known = set(OPS)
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if info.ispkg and not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")
    new = [name for name in OPS if name not in known]
    for name in new:
        globals()[name] = _spec.get(name).function
        __all__.append(name)
    return new


_import_op_folders()
