"""``twins-rt info``: which backends are available here and, for the missing ones, why."""

from __future__ import annotations

import argparse
import platform

NAME = "info"
HELP = "list the op backends available on this machine and why any is missing"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run(args: argparse.Namespace) -> int:
    import importlib
    import json

    import torch

    from twins_rt import __version__, kernel_config, ops

    rows = ops.backend_report()
    extra = {}
    for name, mod in (("warp", "twins_rt.ops._warp_runtime"), ("opencl", "twins_rt.ops._opencl_runtime")):
        row = next(r for r in rows if r["backend"] == name)
        if row["available"]:
            describe = getattr(importlib.import_module(mod), "describe", None)
            extra[name] = describe() if describe else ""
            row["details"] = extra[name]
    cuda = torch.cuda.get_device_name() if torch.cuda.is_available() else "none"
    if args.json:
        print(json.dumps({"twins_rt": __version__, "torch": torch.__version__, "cuda": cuda, "backends": rows,
                          "kernel_config": kernel_config.describe()}, indent=1, default=str))
        return 0
    print(f"twins_rt {__version__}  python {platform.python_version()}  torch {torch.__version__}  cuda: {cuda}")
    for r in rows:
        status = "available" if r["available"] else "MISSING"
        devices = ", ".join(f"{d}: {'/'.join(t)}" for d, t in r["devices"].items())
        print(f"  {r['backend']:<7} {status:<10} {devices}")
        print(f"          {r['description']}")
        if r.get("details"):
            print(f"          {r['details']}")
        if not r["available"]:
            print(f"          why: {r['reason']}")
    print(f"  {kernel_config.describe()}")
    return 0
