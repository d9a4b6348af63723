#!/usr/bin/env bash
# What is left for the GPU after 2026-12-13, in priority order (see the issues' notes).
# One call after `.device/b/gpu-setup.sh install` and `source /tmp/twins-env.sh`:
#   bash benchmarks/gpu_next.sh "$OUT"          (about 9 minutes on a fresh machine)
# Lessons from the first runs: the first CUDA use of the Warp modules builds them (~1-2 min
# on a fresh machine, libmathdx off); every step is time-boxed and archived as it ends.
set -uo pipefail
out=${1:?usage: gpu_next.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
P="python3 -m twins_rt profile --runs 20 --warmup 3"
# 1. issue 2: the matrix on CUDA with strict-fp32 references, then racecheck
step 180 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
step 90 compute-sanitizer --tool racecheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py
# 2. issues 3 + 5: CUDA-graph capture, fp16, batch 4 / 8, against fp32 eager in the same run
step 90 $P profiles/tiny-640x320.toml profiles/large-640x320.toml --batches 4,8 --out "$work/profiles"
step 60 $P --backbones tiny,small,base,large --precision fp16 --no-reference --out "$work/backbones-fp16"
step 40 python3 benchmarks/profiler_breakdown.py profiles/large-640x320.toml --calls 3 --out "$work/breakdown-large.txt"
step 90 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune"
# 3. ops after the review fixes
step 60 python3 benchmarks/bench_ops.py --out "$work/ops" --backends warp --runs 20
# 4. libmathdx (cuBLASDx) tiles for the GEMM-shaped kernels: slow first build, maybe much faster kernels
export TWINS_RT_WARP_MATHDX=1; step 240 python3 benchmarks/bench_ops.py --out "$work/ops-mathdx" --backends warp --runs 20 --groups corr,attention
ls -R "$work" | head -60
