import os

import pytest
import torch

# Tests run on a slow, shared 2-core machine: keep torch from oversubscribing it.
torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture(autouse=True)
def _no_backend_env(monkeypatch):
    """Tests choose backends explicitly; a developer's TWINS_RT_BACKEND must not leak in."""
    monkeypatch.delenv("TWINS_RT_BACKEND", raising=False)
