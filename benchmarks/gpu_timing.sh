#!/usr/bin/env bash
# GPU call B of a session, on the machine call A warmed (Warp modules built); alone on the GPU:
#   bash benchmarks/gpu_timing.sh "$OUT"          (about 9 minutes)
# Issue 5's targets and issue 3's fp16 profile: the fast-path profiles (fp16 + CUDA graph) at
# batch 1 / 4 / 8 against the fp32 eager reference of the same run, KITTI and Cityscapes
# sizes, the four backbones in fp16, the profiler breakdown of the slowest profile, a
# tuning pass, and the ops benchmark after the review fixes.
set -uo pipefail
out=${1:?usage: gpu_timing.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
P="python3 -m twins_rt profile --runs 20 --warmup 3"
step 150 $P profiles/tiny-640x320.toml profiles/large-640x320.toml --batches 4,8 --out "$work/profiles"
step 80 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph"
step 70 $P profiles/kitti-1248x384.toml profiles/cityscapes-2048x1024-instance-flow.toml --no-reference --out "$work/sizes"
step 50 python3 benchmarks/profiler_breakdown.py profiles/large-640x320.toml --calls 3 --out "$work/breakdown-large.txt"
step 100 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune"
[ "${WITH_OPS:-0}" = 1 ] && step 90 python3 benchmarks/bench_ops.py --out "$work/ops" --backends warp --runs 20
ls -R "$work" | head -60
