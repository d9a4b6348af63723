"""``twins-rt tune PROFILE``: search the deployment knobs on this device within a tolerance."""

from __future__ import annotations

import argparse
from pathlib import Path

from twins_rt._files import safe_name
from twins_rt.commands._args import MAX_RUNS, device_flag, min_int, real

NAME = "tune"
HELP = ("search precision, CUDA graph, fused lookup, per-op backends, channels-last (and compile) "
        "for PROFILE on this device; keep settings within tolerance of the fp32 eager model")


#: the default search budget on the CPU, seconds. Decision: on a loaded 2-core machine one
#: cpu-tiny trial took about 70 s and the probe and reference about 140 s, so 360 s of
#: trials keep a plain `twins-rt tune cpu-tiny` under 10 minutes; CUDA trials take seconds
CPU_BUDGET_S = 360.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("profile", help="deployment profile: a TOML path, or the name of a shipped profile "
                                   "(e.g. cpu-tiny; `twins-rt profile --list` shows them)")
    p.add_argument("--out", type=Path, default=Path("outputs/tune"), help="folder for the tuned profile and report")
    p.add_argument("--weights", type=Path, default=None,
                   help="model weights to tune with (recommended): a `twins-rt train` checkpoint or `twins-rt export` "
                        "file builds the model it stores (the profile gives the run-time knobs); a bare state dict "
                        "must fit the profile's architecture (default: random weights)")
    p.add_argument("--device", type=device_flag, default=None, help="override the profile's device (default: the profile's)")
    p.add_argument("--geometry-mean-px", type=real(0.0, lo_open=False), default=0.1,
                   help="tolerance: largest mean |disparity / flow difference| (px) to the fp32 eager model")
    p.add_argument("--geometry-max-px", type=real(0.0, lo_open=False), default=2.0,
                   help="tolerance: largest max |disparity / flow difference| (px) to the fp32 eager model")
    p.add_argument("--segmentation-agreement", type=real(0.0, 1.0, lo_open=False), default=0.99,
                   help="tolerance: smallest fraction of pixels whose parsing label matches the fp32 eager model")
    p.add_argument("--try-compile", action="store_true", help="also try torch.compile (slow to build)")
    p.add_argument("--knobs", default=None,
                   help="comma-separated knobs to search (default: all): precision, cuda_graph, fused_lookup, "
                        "channels_last, cudnn_benchmark, compile, compile_regions, compile_freezing, backends or "
                        "backends.<op>, kernels or kernels.<switch> (recorded_launches, pairwise_forward; "
                        "tile_block_dim and warp_mathdx are reported as not tried: they are fixed per process)")
    p.add_argument("--runs", type=min_int(1, MAX_RUNS), default=5,
                   help="timed runs per round of a candidate; rounds repeat (up to --max-rounds) until the "
                        "p90-p10 spread is within 10%% of the median")
    p.add_argument("--max-rounds", type=min_int(1), default=3, help="most rounds of --runs timed runs per candidate")
    p.add_argument("--trial-limit", type=real(0.0), default=60.0, metavar="SECONDS",
                   help="time limit per trial (build, first forward and timed runs); a trial past it is reported "
                        "'over the limit' (default: 60)")
    p.add_argument("--budget", type=real(0.0), default=None, metavar="SECONDS",
                   help="time budget for the search: trials not started within it are reported as not tried "
                        f"(default: {CPU_BUDGET_S:.0f} on the CPU, so that a first run ends with a report in about "
                        "10 minutes on 2 cores; none on CUDA)")
    p.add_argument("--isolate", action="store_true",
                   help="run each trial in its own process, killed at --trial-limit (stops a forward that never "
                        "returns; costs a fresh import, model build and kernel set-up per trial)")
    p.add_argument("--passes", type=min_int(1), default=2, help="search passes over the knobs")


def run(args: argparse.Namespace) -> int:
    from twins_rt.deploy import load_profile
    from twins_rt.deploy.report import device_name
    from twins_rt.deploy.tune import Tolerance, best_so_far, tune, write_tune_report

    import torch

    from twins_rt.deploy.infer import check_device, check_weights

    from twins_rt.weights import load_model_file
    from twins_rt.deploy.infer import model_overrides_for, profile_for_weights

    profile = load_profile(args.profile)
    check_device(profile, args.device)
    overrides = None
    if args.weights is not None:
        loaded = load_model_file(args.weights)
        if loaded.spec is not None:
            profile = profile_for_weights(profile, loaded)
            overrides = model_overrides_for(loaded)
        check_weights(profile, args.weights, model_overrides=overrides)
    tol = Tolerance(geometry_mean_px=args.geometry_mean_px, geometry_max_px=args.geometry_max_px,
                    segmentation_agreement=args.segmentation_agreement)
    import dataclasses
    import json

    from twins_rt._files import write_text_atomic

    args.out.mkdir(parents=True, exist_ok=True)
    # a profile's name is free text: the file names take it through safe_name (no separator, no '..')
    partial = args.out / f"tune-{safe_name(profile.name)}-trials.json"

    def keep(trials) -> None:
        """Every trial so far, written whole, and the profile chosen so far as ``<name>-tuned.toml``
        (the final report rewrites it): a search cut short keeps both."""
        write_text_atomic(partial, json.dumps([dataclasses.asdict(t) for t in trials], indent=1, default=str))
        best = best_so_far(profile, trials)
        if best is not None:
            write_text_atomic(args.out / f"{safe_name(best.name)}.toml",
                              f"# chosen so far by `twins-rt tune` after {len(trials)} trials (search not finished)\n"
                              + best.to_toml())

    result = tune(profile, device=args.device, weights=args.weights, tolerance=tol, try_compile=args.try_compile,
                  runs=args.runs, max_rounds=args.max_rounds, passes=args.passes, model_overrides=overrides,
                  trial_limit_s=args.trial_limit, isolate=args.isolate,
                  budget_s=args.budget if args.budget is not None else
                  (CPU_BUDGET_S if (args.device or profile.device) == "cpu" else None),
                  knobs=tuple(k.strip() for k in args.knobs.split(",")) if args.knobs else None, on_trial=keep)
    dev = torch.device(args.device or profile.device)
    paths = write_tune_report(result, args.out, device=device_name(dev))
    print(paths[2].read_text())
    print(f"tuned profile: {paths[0]}  ({result.speedup:.2f}x faster than fp32 eager; search {result.seconds:.0f} s)")
    return 0
