"""``twins-rt profile``: latency (median, p90, p99), FPS and peak memory on this device.

Two ways to say what to run (they combine):

- ``twins-rt profile PROFILE ...``: deployment profiles, each a TOML path or the name of a
  shipped profile (``tiny-640x320``; ``--list`` shows them), each with its fp32 eager
  reference, measured in the same run;
- ``twins-rt profile --backbones tiny,small,base,large --size 640x320 [--precision fp16]``:
  one profile per backbone built from the flags (eager, or with ``--cuda-graph`` and
  ``--compile`` the fast path; ``--batch-size N``; ``--batch`` is a hidden alias kept for old
  scripts, as ``--batches`` is of ``--batch-sizes``).

Each profile runs beside its torch-only twin (``--twin``: every op on ``torch``, same precision,
``torch.compile`` and, on CUDA, a CUDA graph: what a user who skips the runtime's kernels would
run), with the ratio, the outputs' largest differences and where each one's time goes
(``profile-breakdown.md``). Default: the compiled twin on CUDA, none on the CPU (a CPU compile of
the whole model takes minutes; ``--twin eager`` is the quick check there).

Writes ``profile.json``, ``profile.md`` and ``profile.png`` (FPS per profile, FPS against
input size) to ``--out``; the library side is :mod:`twins_rt.deploy.report`. When a row's
runs disagree widely (p90 / median above ``report.NOISY_P90_OVER_MEDIAN``) it warns that the
machine looks loaded.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from twins_rt._limits import MAX_NUM_CLASSES
from twins_rt._names import GEOMETRIES, PRECISIONS, TWIN_MODES
from twins_rt.commands._args import MAX_BATCH, MAX_ITERS, MAX_RUNS, MIN_ITERS, add_batch_size, backend_name, device_flag, int_list, min_int, wxh, wxh_list
from twins_rt.errors import ConfigError

NAME = "profile"
#: ``--throughput``'s batch sizes when none are given
THROUGHPUT_BATCHES = (1, 2, 4, 8, 16)
HELP = "time TwInS per deployment profile or per backbone; JSON + markdown table + PNG plot"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("profiles", nargs="*", type=Path,
                   help="deployment profiles: TOML paths or names of shipped profiles (e.g. tiny-640x320, cpu-tiny; "
                        "see --list)")
    p.add_argument("--list", action="store_true", help="list the shipped profiles' names and exit")
    p.add_argument("--backbones", default=None,
                   help="comma-separated backbones (tiny,small,base,large; see `twins-rt models`), one profile "
                        "each built from the flags below (default: none)")
    p.add_argument("--size", type=wxh("--size"), default=(640, 320), metavar="WxH",
                   help="WIDTHxHEIGHT for --backbones (default: 640x320)")
    p.add_argument("--iters", type=min_int(MIN_ITERS, MAX_ITERS), default=12, help="refinement iterations for --backbones")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32", help="precision for --backbones")
    add_batch_size(p, default=1, help="batch size for --backbones")
    p.add_argument("--backend", type=backend_name, default=None,
                   help="twins_rt.ops backend for every op: auto, torch, warp or opencl (default: auto)")
    p.add_argument("--cuda-graph", action="store_true", help="for --backbones: capture the forward in a CUDA graph")
    p.add_argument("--compile", action="store_true",
                   help="for --backbones: torch.compile the whole forward (with --cuda-graph: the deployment fast "
                        "path; each backbone is a cold compile unless --compile-cache holds it)")
    p.add_argument("--geometry", choices=GEOMETRIES, default="stereo", help="geometry task for --backbones")
    p.add_argument("--parsing", choices=("semantic", "instance"), default="semantic",
                   help="parsing task for --backbones")
    p.add_argument("--num-classes", type=min_int(1, MAX_NUM_CLASSES), default=19, help="parsing classes for --backbones")
    p.add_argument("--device", type=device_flag, default=None, help="cuda | cpu (default: each profile's; cuda if available)")
    p.add_argument("--batch-sizes", type=int_list("--batch-sizes", MAX_BATCH), default=(), metavar="N,N",
                   help="also run each profile at these comma-separated batch sizes (default: none)")
    p.add_argument("--batches", dest="batch_sizes", type=int_list("--batches", MAX_BATCH), default=argparse.SUPPRESS,
                   help=argparse.SUPPRESS)  # the old name, a hidden alias
    p.add_argument("--throughput", type=int_list("--throughput", MAX_BATCH), nargs="?", const=THROUGHPUT_BATCHES, default=(),
                   metavar="N,N",
                   help="throughput mode: run each profile (and twin) at these batch sizes (default "
                        f"{','.join(map(str, THROUGHPUT_BATCHES))}) and report images / s and peak memory per batch "
                        "size, as a table and a plot")
    p.add_argument("--sizes", type=wxh_list("--sizes"), default=(), metavar="WxH,WxH",
                   help="also run each profile at these comma-separated WIDTHxHEIGHT sizes (default: none)")
    p.add_argument("--no-reference", action="store_true", help="skip the fp32 eager reference runs")
    p.add_argument("--twin", choices=TWIN_MODES, default=None,
                   help="also time each profile as its torch-only twin: compiled (every op on torch, torch.compile, "
                        "a CUDA graph on CUDA), eager (torch ops, no compile) or off (default: compiled on CUDA, "
                        "off on the CPU)")
    p.add_argument("--breakdown-calls", type=min_int(0), default=None, metavar="N",
                   help="profile N forwards of each profile and twin and write where the time goes to "
                        "profile-breakdown.md (default: 3 with a twin, else 0: none)")
    p.add_argument("--compile-cache", type=Path, default=None, metavar="DIR",
                   help="compiled profiles load their torch.compile artefacts from DIR (per profile and card) and "
                        "save what they compile there: the first call of a later run is a cache hit, not a cold "
                        "compile (the report's first call column says which; default: none)")
    p.add_argument("--warmup", type=min_int(0, MAX_RUNS), default=5, help="untimed runs before timing")
    p.add_argument("--runs", type=min_int(1, MAX_RUNS), default=30, help="timed runs")
    p.add_argument("--weights", type=Path, default=None,
                   help="`twins-rt train` checkpoint or `twins-rt export` file: every profile is built as the model "
                        "it stores (architecture from the file; the profiles give precision, graphs, backends, size, "
                        "iters); default: each profile's own architecture")
    p.add_argument("--out", type=Path, default=Path("outputs/profile"), help="folder for profile.json / .md / .png")


def run(args: argparse.Namespace) -> int:
    import torch

    from twins_rt.deploy import DeployProfile, load_profile
    from twins_rt.deploy.profile import shipped_profiles
    from twins_rt.deploy.report import noise_warning, profile_deployments, write_report
    from twins_rt.ops._registry import every_op_on

    if args.list:
        for name, path in shipped_profiles().items():
            print(f"{name}\t{path}")
        return 0
    profiles = [load_profile(p) for p in args.profiles]
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.backbones:
        backends = every_op_on(args.backend) if args.backend else {}
        for b in (v.strip() for v in args.backbones.split(",") if v.strip()):
            name = f"{b}-{args.size[0]}x{args.size[1]}-{args.precision}" + ("-compile" if args.compile else "")
            profiles.append(DeployProfile(name=name, backbone=b)
                            .replace(geometry=args.geometry, parsing=args.parsing, num_classes=args.num_classes,
                                     size=args.size, batch=args.batch_size, iters=args.iters, precision=args.precision,
                                     backends=backends, fused_lookup=args.geometry == "flow",
                                     cuda_graph=args.cuda_graph, compile=args.compile, device=device))
    if not profiles:
        raise ConfigError("twins-rt profile: give PROFILE files and/or --backbones")
    from twins_rt.deploy.infer import check_device, model_overrides_for, profile_for_weights

    overrides = None
    if args.weights is not None:
        from twins_rt.weights import load_model_file
        from twins_rt.errors import CheckpointError

        loaded = load_model_file(args.weights)
        if loaded.spec is None:
            raise CheckpointError(f"--weights {args.weights}: a bare state dict carries no model configuration; "
                                  "use a `twins-rt train` checkpoint or a `twins-rt export` file")
        profiles = [profile_for_weights(p, loaded) for p in profiles]
        overrides = model_overrides_for(loaded)
    for prof in profiles:
        check_device(prof, args.device)
    # an fp32 eager profile is its own reference
    eager_fp32 = all(p.precision == "fp32" and not p.cuda_graph and not p.compile for p in profiles)
    twin = args.twin or ("compiled" if device == "cuda" else "off")
    breakdown_calls = args.breakdown_calls if args.breakdown_calls is not None else (3 if twin != "off" else 0)
    if args.compile_cache is not None and twin != "compiled" and not any(p.compile for p in profiles):
        raise ConfigError(f"--compile-cache {args.compile_cache}: nothing here compiles (no profile with "
                          f"compile = true, and --twin {twin}); give a compiled profile or --twin compiled")
    if args.compile_cache is not None:  # here, not at the first compiled row's engine: before any work
        from twins_rt.deploy.compile_cache import check_folder

        check_folder(args.compile_cache, label="--compile-cache")
    results = profile_deployments(profiles, device=args.device, reference=not (args.no_reference or eager_fp32),
                                  batches=tuple(dict.fromkeys((*args.batch_sizes, *args.throughput))),
                                  sizes=args.sizes, warmup=args.warmup, runs=args.runs,
                                  model_overrides=overrides, twin=twin, breakdown_calls=breakdown_calls,
                                  compile_cache=args.compile_cache,
                                  # the report so far after every row: a run cut short keeps what it measured
                                  on_result=lambda rows: write_report(rows, args.out, stem="profile", with_plot=False))
    paths = write_report(results, args.out, stem="profile")
    print(paths[1].read_text())
    print("wrote " + ", ".join(str(p) for p in paths))
    warning = noise_warning(results)
    if warning:
        print(f"twins-rt profile: {warning}", file=sys.stderr)
    return 1 if any(r.error for r in results) else 0
