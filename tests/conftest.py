import os

import pytest
import torch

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
