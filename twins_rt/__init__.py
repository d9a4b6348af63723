"""twins_rt: a GPU-kernel runtime for TwInS (joint scene parsing and stereo / optical flow).

``twins_rt.ops`` holds the hot operations (torch reference, Warp and OpenCL kernels);
``twins_rt.create_model`` builds the full model on top of them.
"""

__version__ = "0.1.0"


def create_model(*args, **kwargs):
    """Build a TwInS model; see :func:`twins_rt.models.create_model`."""
    from twins_rt.models import create_model as _create

    return _create(*args, **kwargs)


__all__ = ["create_model", "__version__"]
