import os

import pytest
import torch
from _opencl_probe import opencl_cpu_unusable

# Tests run on a slow, shared 2-core machine: keep torch from oversubscribing it. Under
# pytest-xdist (``-n N``) the cores are shared among the workers, and the processes the tests
# start inherit the same share through OMP_NUM_THREADS.
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_threads = max(1, min(2, os.cpu_count() or 1) // _workers)
if _workers > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(_threads))
torch.set_num_threads(_threads)


@pytest.fixture(autouse=True)
def _no_backend_env(monkeypatch):
    """Tests choose backends explicitly; a developer's TWINS_RT_BACKEND must not leak in."""
    monkeypatch.delenv("TWINS_RT_BACKEND", raising=False)


@pytest.fixture
def warp_launches(monkeypatch) -> list[str]:
    """The keys of the Warp kernels the test launches (plain and tiled), in launch order."""
    from twins_rt.ops import _warp_runtime as rt

    taken: list[str] = []
    for name in ("launch", "launch_tiled"):
        real = getattr(rt, name)
        monkeypatch.setattr(rt, name, lambda k, *a, _real=real, **kw: taken.append(k.key) or _real(k, *a, **kw))
    return taken


@pytest.fixture
def warp_float16_on_cpu(monkeypatch) -> None:
    """CUDA's float16 Warp path on the CPU: the registry keeps float16 off Warp's CPU backend, but
    the float16 kernel overloads and the launchers' dtype handling are the code CUDA runs, so
    the test allows it."""
    import torch

    from twins_rt.ops import _registry

    monkeypatch.setitem(_registry.BACKENDS["warp"].dtypes, "cpu", (torch.float32, torch.float64, torch.float16))


def _needs_opencl(item: pytest.Item) -> bool:
    """A test of the OpenCL backend: parametrised with it, in its own file, or marked."""
    callspec = getattr(item, "callspec", None)
    if callspec is not None and "opencl" in [v for v in callspec.params.values() if isinstance(v, str)]:
        return True
    return item.get_closest_marker("opencl") is not None or item.path.name == "test_opencl_runtime.py"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "opencl: needs a usable OpenCL device (skipped, with the reason, without one)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    wanted = [item for item in items if _needs_opencl(item)]
    reason = opencl_cpu_unusable() if wanted else None
    if reason is not None:
        skip = pytest.mark.skip(reason=f"no usable OpenCL device here: {reason}")
        for item in wanted:
            item.add_marker(skip)
