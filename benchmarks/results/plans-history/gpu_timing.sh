#!/usr/bin/env bash
# Kept as the record of an earlier plan; not run any more. The current plans: benchmarks/plans/*.toml.
# GPU call A of a session (after gpu-setup.sh install, source /tmp/twins-env.sh), alone on the GPU:
#   bash benchmarks/gpu_timing.sh "$OUT"          (about 9 minutes)
# 1. capture_probe: every op alone and the Tiny profile under CUDA-graph capture (this also
#    builds the Warp CUDA modules, so the timed steps start warm);
# 2. issue 5's targets and issue 3's fp16 profile: the fast-path profiles (fp16 + CUDA graph)
#    at batch 1 / 4 / 8 against the fp32 eager reference of the same run, the four backbones
#    in fp16, the profiler breakdown of the slowest profile, a tuning pass, KITTI and
#    Cityscapes sizes (WITH_OPS=1: also the ops benchmark).
set -uo pipefail
. "$(dirname "$0")/gpu_lib.sh"
setup "${1:?usage: gpu_timing.sh OUT_DIR}"
step 120 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
step 150 $P profiles/tiny-640x320.toml profiles/large-640x320.toml --batch-sizes 4,8 --out "$work/profiles"
step 80 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph"
step 50 python3 benchmarks/profiler_breakdown.py profiles/large-640x320.toml --calls 3 --out "$work/breakdown-large.txt"
step 100 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune"
step 60 $P profiles/kitti-1248x384.toml profiles/cityscapes-2048x1024-instance-flow.toml --no-reference --runs 10 --out "$work/sizes"
[ "${WITH_OPS:-0}" = 1 ] && step 90 python3 benchmarks/bench_ops.py --out "$work/ops" --backends warp --runs 20
finish
