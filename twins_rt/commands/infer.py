"""``twins-rt infer --profile P --target A.png --source B.png``: geometry, uncertainty, segmentation."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "infer"
HELP = "run one image pair through a deployment profile; write colour-mapped PNGs and raw arrays"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", type=Path, required=True, help="deployment profile (TOML)")
    p.add_argument("--target", type=Path, required=True, help="left image (stereo) or frame t (flow)")
    p.add_argument("--source", type=Path, required=True, help="right image (stereo) or frame t+1 (flow)")
    p.add_argument("--weights", type=Path, default=None, help="model weights (.pt/.pth/.safetensors)")
    p.add_argument("--device", default=None, help="override the profile's device")
    p.add_argument("--out", type=Path, default=Path("outputs/infer"))


def run(args: argparse.Namespace) -> int:
    from twins_rt.deploy import load_profile
    from twins_rt.deploy.infer import infer_pair

    written = infer_pair(load_profile(args.profile), args.target, args.source, args.out, weights=args.weights,
                         device=args.device)
    for name, path in written.items():
        print(f"{name:13s} {path}")
    return 0
