"""``twins-rt infer --left A --right B [--weights W] [--profile P]``: pairs at their own size, raw files + pictures.

``--left`` / ``--right`` (stereo; ``-l`` / ``-r``) are ``--target`` / ``--source`` (flow's names,
also accepted for stereo): files, folders (their images, sorted) or globs, quoted or expanded
by the shell into several paths, matched in sorted order; for a flow model ``--source`` may be
left out, and consecutive frames of ``--target`` are the pairs. See
:mod:`twins_rt.deploy.infer` for the outputs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from twins_rt.commands._args import MAX_ITERS, MIN_ITERS, device_flag, min_int, wxh
from twins_rt.errors import ConfigError

def _outputs(text: str) -> frozenset[str]:
    from twins_rt.deploy.infer import parse_outputs

    try:
        return parse_outputs(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--outputs ")) from exc


NAME = "infer"
HELP = ("run image pairs (files, folders or globs) through a model at their own size; write disparity / flow "
        "(PFM, .flo, KITTI PNG, .npy), uncertainty, masks (PNG + JSON) and colour-barred pictures")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--left", "-l", "--target", dest="target", nargs="+", required=True, metavar="PATH",
                   help="the reference image(s): left (stereo; disparity is given for its pixels) or frame t (flow, "
                        "where it is --target): files, folders or globs (several paths, or a glob the shell expanded)")
    p.add_argument("--right", "-r", "--source", dest="source", nargs="+", default=None, metavar="PATH",
                   help="the right image(s) (stereo) or frame(s) t+1 (flow: --source), matched to --left in sorted "
                        "order; flow only: leave out to pair consecutive frames of --target (default: none)")
    p.add_argument("--weights", type=Path, default=None,
                   help="`twins-rt train` checkpoint, `twins-rt export` .safetensors (the model is built from the "
                        "config they store) or a bare state dict (must fit the profile); default: none, random init")
    p.add_argument("--teacher", action="store_true", help="use the EMA teacher of a semi-supervised checkpoint "
                   "(default: the student)")
    p.add_argument("--profile", type=Path, default=None,
                   help="deployment profile (a TOML file or a shipped profile's name, e.g. cpu-tiny) for the run-time knobs: precision, CUDA graph, backends, device, "
                        "iters (default: fp32 eager on CUDA if available, else CPU)")
    p.add_argument("--iters", type=min_int(MIN_ITERS, MAX_ITERS), default=None,
                   help="refinement iterations (default: the profile's, else the checkpoint's)")
    p.add_argument("--size", type=wxh("--size"), default=None, metavar="WxH",
                   help="WIDTHxHEIGHT: resize to this size instead of running at the images' own size "
                        "(padded to a multiple of 32 either way; default: own size)")
    p.add_argument("--max-disp", type=float, default=None,
                   help="disparity colour range [0, MAX] px (default: each map's maximum, written on its colour bar)")
    p.add_argument("--score-threshold", type=float, default=0.5,
                   help="instance models: keep instances scoring at least this (default: 0.5)")
    p.add_argument("--outputs", type=_outputs, default=None, metavar="KINDS",
                   help="comma-separated kinds of file per pair: pfm (disparity.pfm / flow.flo), png (the colour "
                        "picture), kitti (KITTI uint16 PNG), npy (float32 array), uncertainty (.npy + .png), seg "
                        "(masks PNG + JSON, overlay); or all (default: pfm,png)")
    p.add_argument("--device", type=device_flag, default=None, help="override the profile's device, e.g. cpu (default: the profile's)")
    p.add_argument("--compile-cache", type=Path, default=None, metavar="DIR",
                   help="with a compiled --profile: load its torch.compile artefacts for this card from DIR and save "
                        "what is compiled there, so the next start skips the cold compile (default: none)")
    p.add_argument("--aot-package", type=Path, default=None, metavar="DIR",
                   help="with a compiled --profile (compile = true, compile_regions = false): run its forward as "
                        "the AOTInductor package for this card, weights and input size in DIR, building it there "
                        "when missing, instead of compiling (not with --compile-cache; default: none)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar (default: shown)")
    p.add_argument("--out", type=Path, default=Path("outputs/infer"), help="output folder (default: outputs/infer)")


def run(args: argparse.Namespace) -> int:
    from twins_rt.data.benchmarks import pair_paths
    from twins_rt.deploy import load_profile
    from tqdm import tqdm

    from twins_rt.deploy.infer import InferOptions, infer_pairs

    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"--out {args.out}: exists and is not a folder; give a folder for the outputs")
    pairs = pair_paths(args.target, args.source, task="flow" if args.source is None else "stereo")
    print(f"found {len(pairs)} pair(s)")
    options = InferOptions(iters=args.iters, size=args.size, max_disp=args.max_disp,
                           score_threshold=args.score_threshold, progress=args.progress, teacher=args.teacher,
                           **({"outputs": args.outputs} if args.outputs is not None else {}))
    profile = load_profile(args.profile) if args.profile is not None else None
    if args.compile_cache is not None and (profile is None or not profile.compile):
        raise ConfigError(f"--compile-cache {args.compile_cache}: needs a --profile with compile = true "
                          f"({'none given' if profile is None else f'{profile.name!r} does not compile'})")
    if args.aot_package is not None:
        if profile is None or not profile.compile or profile.compile_regions:
            raise ConfigError(f"--aot-package {args.aot_package}: needs a --profile with compile = true and "
                              f"compile_regions = false ({'none given' if profile is None else repr(profile.name)})")
        if args.compile_cache is not None:
            raise ConfigError("--aot-package and --compile-cache: give one (the package is the compiled forward)")
        if args.weights is None:
            raise ConfigError(f"--aot-package {args.aot_package}: needs --weights (a package holds the weights; "
                              "without them every start is a new random model and builds a new package)")
        if args.aot_package.exists() and not args.aot_package.is_dir():
            raise ConfigError(f"--aot-package {args.aot_package}: exists and is not a folder; give a folder")
    written = infer_pairs(profile, pairs, args.out, weights=args.weights, device=args.device, options=options,
                          compile_cache=args.compile_cache, aot_package=args.aot_package, require_geometry="flow" if args.source is None else None, report=tqdm.write)
    if len(written) == 1:
        for name, path in written[0].items():
            print(f"{name:16s} {path}")
    else:
        print(f"{len(written)} pairs written under {args.out} (one folder each; infer.json lists them)")
    return 0
