#!/usr/bin/env bash
# Kept as the record of what produced this folder; not run from here (it sourced gpu_lib.sh as it was then:
# git show bb86864:benchmarks/gpu_lib.sh). The current plans: benchmarks/plans/*.toml.
# Second GPU call of 2026-12-13 (after gpu_all.sh): correctness matrix again (strict-fp32
# references), the new pairwise kernel, the model per backbone (fp32 eager; fp16 + CUDA
# graph), the deployment profiles with batch 4 / 8, a profiler breakdown, tuning, the
# size sweep. Steps in priority order, each time-boxed; results archived after each step.
set -uo pipefail
out=${1:?usage: gpu_final.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
P="python3 -m twins_rt profile --runs 20 --warmup 3"
step 80 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
step 70 $P --backbones tiny,small,base,large --precision fp32 --out "$work/backbones-fp32"
step 70 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph"
step 60 $P profiles/tiny-640x320.toml profiles/large-640x320.toml --batch-sizes 4,8 --out "$work/profiles"
step 25 python3 benchmarks/profiler_breakdown.py profiles/large-640x320.toml --calls 3 --out "$work/breakdown-large-fp16.txt"
step 30 python3 benchmarks/bench_ops.py --out "$work/ops-pairwise" --backends warp --groups pairwise --runs 20
step 60 python3 -m twins_rt tune profiles/tiny-640x320.toml --knobs precision,cuda_graph,fused_lookup,backends.linear_attention --passes 1 --runs 10 --out "$work/tune"
step 45 $P profiles/kitti-1248x384.toml profiles/cityscapes-2048x1024-instance-flow.toml --sizes 320x160,960x480,1280x640 --no-reference --out "$work/sizes"
ls -R "$work" | head -50
