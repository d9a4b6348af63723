"""FLOPs of one TwInS forward, per module, for each backbone: the compute floor under an FPS.

    python benchmarks/flops.py --backbones tiny,small,base,large --out benchmarks/results/flops

Counts with ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and convolutions, the
multiply-adds counted as 2 FLOPs; elementwise work is not counted) over one forward on the
CPU, with the pure-torch op backend and the fused lookup (the volume's matmul is then not
counted: the per-iteration lookup's dot products are, as the reference computes them).
Writes ``flops.json`` and ``flops.md``: GFLOP per image for the whole model and its parts,
and, given ``--fps`` from a measured profile, the TFLOP/s that FPS implies.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from twins_rt.commands._args import wxh

#: the parts reported, by their path in the model (``TwinsModel.<part>``)
PARTS = ("encoder", "refinement", "fusion", "pixel_decoder", "decoder", "uncertainty")


def count(backbone: str, *, size: tuple[int, int], iters: int, geometry: str = "stereo", parsing: str = "semantic",
          num_classes: int = 19, overrides: dict | None = None) -> dict:
    """GFLOP of one forward of one image pair, total and per part (random weights)."""
    import twins_rt
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    model = twins_rt.create_model(backbone, geometry=geometry, parsing=parsing, num_classes=num_classes,
                                  backend="torch", corr_impl="fused", **(overrides or {})).eval()
    w, h = size
    x = torch.rand(1, 3, h, w)
    # FlopCounterMode's module tracker needs autograd on (its hooks register grad hooks), so
    # the forward runs with grad; the weights' grads are never computed
    counter = FlopCounterMode(display=False, depth=2)
    with counter:
        model(x, x.flip(-1), iters=iters)
    per_module = {k: sum(v.values()) / 1e9 for k, v in counter.get_flop_counts().items()}
    return {"backbone": backbone, "size": [w, h], "iters": iters, "geometry": geometry, "parsing": parsing,
            "gflop": counter.get_total_flops() / 1e9,
            "parts": {p: per_module.get(f"TwinsModel.{p}", 0.0) for p in PARTS}}


def _fps(text: str) -> dict[str, float]:
    out = {}
    for item in filter(None, text.split(",")):
        name, _, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected backbone=FPS pairs such as tiny=96.0, got {item!r}") from None
        if out[name.strip()] <= 0:
            raise argparse.ArgumentTypeError(f"FPS must be > 0, got {item!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backbones", default="tiny,small,base,large", help="comma-separated backbones")
    p.add_argument("--size", type=wxh("--size", multiple_of=32), default=(640, 320),
                   help="WIDTHxHEIGHT (default 640x320)")
    p.add_argument("--iters", type=int, default=12, help="refinement iterations (default 12)")
    p.add_argument("--fps", type=_fps, default={}, help="measured FPS per backbone (tiny=96.0,...): adds TFLOP/s")
    p.add_argument("--out", type=Path, required=True, help="output folder (flops.json, flops.md)")
    a = p.parse_args(argv)
    if a.iters < 2:
        p.error(f"--iters must be >= 2 (the uncertainty head compares iterations), got {a.iters}")
    from twins_rt.deploy.profile import BACKBONES

    backbones = [b.strip() for b in a.backbones.split(",") if b.strip()]
    bad = [b for b in backbones if b not in BACKBONES]
    if bad or not backbones:
        p.error(f"--backbones must name some of {', '.join(BACKBONES)}, got {a.backbones!r}")
    unknown_fps = sorted(set(a.fps) - set(backbones))
    if unknown_fps:
        p.error(f"--fps names backbones not in --backbones: {unknown_fps}")
    rows = []
    for b in backbones:
        row = count(b, size=a.size, iters=a.iters)
        if b in a.fps:
            row["fps"] = a.fps[b]
            row["tflops_per_s"] = row["gflop"] * a.fps[b] / 1e3
        rows.append(row)
        print(f"{b}: {row['gflop']:.1f} GFLOP per image", flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "flops.json").write_text(json.dumps(rows, indent=1))
    w, h = a.size
    lines = [f"# FLOPs of one TwInS forward ({w}x{h}, {a.iters} iterations, stereo + semantic, per image pair)", "",
             "| backbone | GFLOP | " + " | ".join(PARTS) + " | FPS | TFLOP/s |",
             "|---|---|" + "---|" * len(PARTS) + "---|---|"]
    for r in rows:
        parts = " | ".join(f"{r['parts'][k]:.1f}" for k in PARTS)
        fps = f"{r['fps']:.1f} | {r['tflops_per_s']:.1f}" if "fps" in r else "- | -"
        lines.append(f"| {r['backbone']} | {r['gflop']:.1f} | {parts} | {fps} |")
    (a.out / "flops.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
