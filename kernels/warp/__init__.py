"""Kernel sources of twins_rt: Warp kernel modules (``warp/``) and OpenCL C (``opencl/``).

Installed, this folder is the package ``twins_rt.kernels``; in a source tree it is the
top-level ``kernels/`` folder. Load it through :mod:`twins_rt._kernel_loader`, which
finds either.
"""
