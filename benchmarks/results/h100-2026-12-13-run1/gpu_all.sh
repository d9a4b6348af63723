#!/usr/bin/env bash
# Kept as the record of what produced this folder; not run from here (it sourced gpu_lib.sh as it was then:
# git show bb86864:benchmarks/gpu_lib.sh). The current plans: benchmarks/plans/*.toml.
# One GPU call for everything, each step time-boxed, results archived after EVERY step so
# whatever finished comes back even if the call is cut short (the device returns <= 8 files):
#   bash benchmarks/gpu_all.sh "$OUT"    (after gpu-setup.sh install; source /tmp/twins-env.sh)
# Steps: warp CUDA compile timing, `twins-rt check` on CUDA (float32 + float16), op benchmarks,
# deployment profiles (tiny, large: fp16 CUDA graph vs fp32 eager), compute-sanitizer memcheck.
set -uo pipefail
out=${1:?usage: gpu_all.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
{ nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv; python3 -m twins_rt info; } > "$work/info.txt" 2>&1
step ${T_COMPILE:-150} python3 benchmarks/warp_compile_times.py
step ${T_CHECK:-150} python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
step ${T_BENCH:-200} python3 benchmarks/bench_ops.py --out "$work" --backends warp --runs 20 ${BENCH_ARGS:-}
step ${T_PROFILE:-150} python3 -m twins_rt profile profiles/tiny-640x320.toml profiles/large-640x320.toml --runs 20 --out "$work/profile"
step ${T_SAN:-90} compute-sanitizer --tool memcheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py
ls -R "$work" | head -40
