"""Loading a ``benchmarks/*.py`` script as a module in tests (the scripts are not a package), and
the environment a script run as ``python3 benchmarks/x.py`` needs to import this tree's package."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` as the module ``<name>``, registered in ``sys.modules``
    (dataclasses resolve a module's annotations through it)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def script_env(**extra: str) -> dict[str, str]:
    """This process's environment with this tree first on PYTHONPATH: the scripts import the
    package instead of editing ``sys.path``, and an installed copy elsewhere must not answer."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}
