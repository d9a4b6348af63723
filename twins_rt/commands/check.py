"""``twins-rt check``: the correctness matrix on this machine's devices."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from twins_rt._files import write_text_atomic
from twins_rt._names import TORCH_DTYPE_NAMES, canonical_precision
from twins_rt.errors import ConfigError

NAME = "check"
HELP = ("run every op x backend x dtype against the torch reference (forward and gradients) "
        "on this machine's devices; exit code 1 on any failure")

#: ``--precisions`` names (canonical spelling, torch's names accepted too: ``twins_rt._names``)
_PRECISIONS = tuple(TORCH_DTYPE_NAMES)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--devices", default=None,
                   help="comma-separated devices (default: cpu, plus cuda when available)")
    p.add_argument("--backends", default=None, help="comma-separated backends (default: all)")
    p.add_argument("--ops", default=None, help="comma-separated ops (default: all)")
    p.add_argument("--precisions", "--dtypes", dest="precisions", default=None,
                   help="comma-separated precisions for every device: fp32, fp64, fp16, bf16 (torch's float32, ... "
                        "too; --dtypes is the old name) (default: cpu fp32,fp64; cuda fp32,fp16)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here (default: not written)")
    p.add_argument("--markdown", type=Path, default=None, help="also write the table as markdown here (default: not written)")


def _split(value: str | None, flag: str) -> list[str] | None:
    """Comma-separated names; ``None`` when the flag was not given, an error when it was given empty."""
    if value is None:
        return None
    names = [v.strip() for v in value.split(",") if v.strip()]
    if not names:
        raise ConfigError(f"{flag}: expected comma-separated names, got {value!r}")
    return names


def run(args: argparse.Namespace) -> int:
    import torch

    from twins_rt import ops, verify

    devices = _split(args.devices, "--devices") or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    for d in devices:
        if d not in ("cpu", "cuda"):
            raise ConfigError(f"--devices: expected cpu and/or cuda, got {d!r}")
        if d == "cuda" and not torch.cuda.is_available():
            raise ConfigError("--devices cuda: torch sees no CUDA device here")
    dtypes = None
    if args.precisions is not None:
        try:
            names = [canonical_precision(n, what="--precisions", allowed=_PRECISIONS) for n in _split(args.precisions, "--precisions")]
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        dtypes = {d: tuple(getattr(torch, TORCH_DTYPE_NAMES[n]) for n in names) for d in devices}
    chosen = {}
    for name, valid in (("--backends", list(ops.BACKENDS)), ("--ops", list(ops.OPS))):
        given = chosen[name] = _split(getattr(args, name[2:]), name)
        if given and any(g not in valid for g in given):
            raise ConfigError(f"{name}: expected names from {valid}, got {given}")
    # Decision D-49: a backend this machine cannot run at all (not installed, no usable device)
    # is listed with its reason and left out when --backends did not name it: check then says
    # what it could not check instead of failing every row of it. Named, its rows run and fail.
    unusable = {} if chosen["--backends"] else {
        b: why for b in ops.BACKENDS if (why := ops.BACKENDS[b].unavailable_reason()) is not None}
    backends = chosen["--backends"] or ([b for b in ops.BACKENDS if b not in unusable] if unusable else None)
    rows = verify.run_matrix(devices=devices, backends=backends, dtypes=dtypes, ops_filter=chosen["--ops"])
    if not rows:  # e.g. --backends torch: the kernel backends are what check compares with the reference
        raise ConfigError(f"the selection (--devices {','.join(devices)}, --backends {args.backends or 'all'}, "
                          f"--ops {args.ops or 'all'}) has no op x backend rows to check; the rows compare the "
                          f"kernel backends (warp, opencl) and the torch backend's own paths with the reference")
    table = verify.format_table(rows)
    if torch.cuda.is_available() and "cuda" in devices:
        header = f"device: cuda = {torch.cuda.get_device_name()}, torch {torch.__version__}"
    else:
        header = f"device: cpu, torch {torch.__version__}"
    print(header)
    print(table)
    failed = [r for r in rows if not r.passed]
    print(f"\n{len(rows) - len(failed)} of {len(rows)} rows pass" + (f"; {len(failed)} FAIL" if failed else ""))
    notes = [f"not checked: backend {b!r} is unavailable here: {why}" for b, why in unusable.items()]
    for note in notes:
        print(note)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.json, json.dumps({"header": header, "rows": [r.as_dict() for r in rows],
                                                 "unavailable": unusable}, indent=1))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.markdown, f"{header}\n\n{table}\n" + "".join(f"\n{n}\n" for n in notes))
    return 1 if failed or not rows else 0
