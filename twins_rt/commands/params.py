"""``twins-rt params``: parameter counts of the TwInS backbones next to the paper's (no forward is run)."""

from __future__ import annotations

import argparse

from twins_rt._limits import MAX_NUM_CLASSES
from twins_rt._names import GEOMETRIES
from twins_rt.commands._args import min_int

NAME = "params"
HELP = "parameter counts per backbone (and per part) next to the paper's 67.77 / 89.40 / 137.97 / 275.89 M"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backbones", default="tiny,small,base,large", help="comma-separated backbone names (see `twins-rt models`)")
    p.add_argument("--geometry", choices=GEOMETRIES, default="stereo", help="geometry task")
    p.add_argument("--parsing", choices=("semantic", "instance"), default="semantic", help="parsing task")
    p.add_argument("--num-classes", type=min_int(1, MAX_NUM_CLASSES), default=19, help="parsing classes")
    p.add_argument("--cta-stages", type=int, choices=(3, 4), default=None,
                   help="adapter stages: 4 (the default model, the spec) or 3 (ablation); default: both tables")
    p.add_argument("--parts", action="store_true", help="also print the count of every part")


def run(args: argparse.Namespace) -> int:
    from twins_rt.models.params import params_table

    backbones = [b.strip() for b in args.backbones.split(",") if b.strip()]
    for stages in ((args.cta_stages,) if args.cta_stages else (4, 3)):
        print(params_table(backbones, geometry=args.geometry, parsing=args.parsing, num_classes=args.num_classes,
                           cta_stages=stages, parts=args.parts))
    return 0
