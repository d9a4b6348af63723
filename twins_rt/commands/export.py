"""``twins-rt export CHECKPOINT --out FILE.safetensors [--fp16] [--teacher]``: weights for deployment.

Writes the model weights only (no optimiser, scheduler or RNG state) as safetensors, with
the resolved model configuration in the file's metadata (``twins_rt.model``), so
``infer`` / ``eval`` / ``profile`` / ``tune`` build the right model from it alone.
"""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "export"
HELP = "write a checkpoint's weights as safetensors (optionally fp16) with its model config in the metadata"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", type=Path, nargs="?", default=None,
                   help="checkpoint written by `twins-rt train` (or an earlier export); or give it as --weights")
    p.add_argument("--weights", type=Path, default=None, help="the checkpoint, as the other commands name it, instead of the positional CHECKPOINT "
                   "(default: none: the positional one)")
    p.add_argument("--out", type=Path, required=True, help="output file, FILE.safetensors")
    p.add_argument("--fp16", action="store_true", help="store floating-point weights as float16 (half the size; "
                   "loaded back into a float32 model; default: float32)")
    p.add_argument("--teacher", action="store_true", help="export the EMA teacher of a semi-supervised checkpoint "
                   "(default: the student)")


def run(args: argparse.Namespace) -> int:
    from twins_rt.errors import ConfigError
    from twins_rt.weights import export_weights

    if args.checkpoint is not None and args.weights is not None and args.checkpoint != args.weights:
        raise ConfigError(f"--weights {args.weights} and CHECKPOINT {args.checkpoint}: give the checkpoint once")
    args.checkpoint = args.checkpoint if args.checkpoint is not None else args.weights
    if args.checkpoint is None:
        raise ConfigError("CHECKPOINT: expected the checkpoint to export (positional, or --weights FILE)")
    out = export_weights(args.checkpoint, args.out, fp16=args.fp16, teacher=args.teacher)
    src, dst = args.checkpoint.stat().st_size, out.stat().st_size
    print(f"wrote {out} ({dst / 1e6:.2f} MB; {args.checkpoint} is {src / 1e6:.2f} MB)")
    return 0
