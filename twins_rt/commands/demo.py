"""``twins-rt demo``: a real stereo pair (Middlebury's motorcycle, shipped with scikit-image)
through ``infer`` at its own size, scored against its ground truth.

The pair is ``skimage.data.stereo_motorcycle()`` (741 x 500, Middlebury 2014 at a quarter
of full resolution, with its ground-truth disparity). It is written as ``left.png``,
``right.png`` and ``disp0GT.pfm`` under ``--out``; ``infer`` runs on it exactly as on any
pair (``--weights``: a ``twins-rt train`` checkpoint or an export) and ``demo.json`` holds
EPE and bad-2.0 / bad-4.0 in percent (Middlebury's measures, on the pixels with finite ground
truth; printed as ``eval`` prints its table), for the model and OpenCV's SGBM;
``comparison.png`` shows the image, prediction, ground truth, error map and SGBM side by side.
Without scikit-image the command says how to get it (one line, exit 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from twins_rt.commands._args import MAX_ITERS, MIN_ITERS, device_flag, min_int

NAME = "demo"
HELP = ("run the Middlebury motorcycle pair (from scikit-image) through infer at its own size and score it "
        "against its ground truth")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", type=Path, default=None,
                   help="`twins-rt train` checkpoint or `twins-rt export` file (default: none, random init)")
    p.add_argument("--profile", type=Path, default=None, help="deployment profile (a file or a shipped name, e.g. cpu-tiny) for the run-time knobs "
                   "(default: fp32 eager on CUDA if available, else CPU)")
    p.add_argument("--iters", type=min_int(MIN_ITERS, MAX_ITERS), default=None, help="refinement iterations (default: the checkpoint's)")
    p.add_argument("--max-disp", type=float, default=None,
                   help="disparity colour range [0, MAX] px (default: the ground truth's maximum)")
    p.add_argument("--device", type=device_flag, default=None, help="e.g. cpu (default: the profile's)")
    p.add_argument("--no-sgbm", dest="sgbm", action="store_false",
                   help="leave out OpenCV's SGBM beside the model (default: shown and scored, about a second)")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder (default: outputs/demo)")


def run(args: argparse.Namespace) -> int:
    from twins_rt.deploy.demo import run_demo

    from twins_rt.eval.runner import metrics_table

    result = run_demo(args.out, weights=args.weights, profile=args.profile, iters=args.iters,
                      max_disp=args.max_disp, device=args.device, sgbm=args.sgbm)
    print(metrics_table([result]))  # the table eval prints: EPE px, bad-k in percent
    print(f"valid pixels {100 * result['valid_share']:.1f} %")
    print(f"wrote {args.out} (comparison.png: image, prediction, ground truth, error, SGBM; raw files; demo.json)")
    return 0
