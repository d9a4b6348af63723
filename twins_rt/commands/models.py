"""``twins-rt models``: the backbones and task variants there are, like ``timm.list_models``.

Library side: :mod:`twins_rt.models.catalog` (models built on the meta device for the counts).
"""

from __future__ import annotations

import argparse
import json

from twins_rt._limits import MAX_NUM_CLASSES
from twins_rt.commands._args import min_int
from twins_rt.errors import ConfigError

NAME = "models"
HELP = ("list the backbones (with their timm model names and parameter counts) and the geometry x parsing "
        "variants; --json for machine output")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backbones", default=None,
                   help="comma-separated backbones to describe (default: all, the paper's four first)")
    p.add_argument("--num-classes", type=min_int(1, MAX_NUM_CLASSES), default=19, help="parsing classes for the parameter counts")
    p.add_argument("--json", action="store_true", help="print JSON instead of a markdown table (default: table)")
    p.add_argument("--names", action="store_true",
                   help="print only the backbone names, one a line, what --backbone accepts (default: the table)")
    p.add_argument("--no-params", dest="params", action="store_false",
                   help="skip the parameter counts (default: counted, about 0.2 s per variant)")


def run(args: argparse.Namespace) -> int:
    from twins_rt.models.catalog import describe_models, list_models, models_table, variants

    if args.names:
        print("\n".join(list_models()))
        return 0
    backbones = None
    if args.backbones is not None:
        backbones = [b.strip() for b in args.backbones.split(",") if b.strip()]
        unknown = [b for b in backbones if b not in list_models()]
        if unknown or not backbones:
            raise ConfigError(f"--backbones: unknown backbone(s) {unknown}; expected names from {list_models()}"
                              if unknown else f"--backbones: expected comma-separated names, got {args.backbones!r}")
    infos = describe_models(backbones, num_classes=args.num_classes, count=args.params)
    if args.json:
        print(json.dumps({"backbones": [i.as_dict() for i in infos], "num_classes": args.num_classes,
                          "variants": [{"geometry": g, "parsing": p, "name": f"{g}-{p}"} for g, p in variants()]},
                         indent=1))
    else:
        print(models_table(infos, num_classes=args.num_classes))
    return 0
