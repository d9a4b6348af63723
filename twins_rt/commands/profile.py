"""``twins-rt profile``: params, latency (median, p90) and FPS per backbone (see :mod:`twins_rt.models.profiling`)."""

from __future__ import annotations

import argparse

NAME = "profile"
HELP = "time the full TwInS forward per backbone; writes JSON + markdown table + PNG plot"


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--size must be WIDTHxHEIGHT, e.g. 640x320, got {text!r}") from exc
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backbones", default="tiny,small,base,large", help="comma-separated backbone names")
    p.add_argument("--size", type=_size, default=(640, 320), help="WIDTHxHEIGHT (multiples of 32), default 640x320")
    p.add_argument("--iters", type=int, default=12, help="refinement iterations")
    p.add_argument("--precision", choices=("fp32", "fp16", "bf16"), default="fp32")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--backend", default=None, help="twins_rt.ops backend (default: auto)")
    p.add_argument("--device", default=None, help="cuda | cpu (default: cuda if available)")
    p.add_argument("--geometry", choices=("stereo", "flow"), default="stereo")
    p.add_argument("--parsing", choices=("semantic", "instance"), default="semantic")
    p.add_argument("--num-classes", type=int, default=19)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--out", default=None, help="folder for profile.json / profile.md / profile.png")


def run(args: argparse.Namespace) -> int:
    import torch

    from twins_rt.models.profiling import markdown_table, profile

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    width, height = args.size
    results = profile([b.strip() for b in args.backbones.split(",") if b.strip()], height=height, width=width,
                      iters=args.iters, precision=args.precision, batch=args.batch, backend=args.backend,
                      device=device, warmup=args.warmup, repeats=args.repeats, geometry=args.geometry,
                      parsing=args.parsing, num_classes=args.num_classes, out_dir=args.out)
    print(markdown_table(results))
    return 0
