#!/usr/bin/env bash
# The ops' GPU run (issue 2), on the GPU machine after `.device/b/gpu-setup.sh install` and
# `source /tmp/twins-env.sh`:  bash benchmarks/gpu_ops.sh "$OUT"
# Writes: info.txt (device, backends), check_cuda.{json,md} (correctness matrix on CUDA,
# float32 + float16), sanitizer.txt (compute-sanitizer memcheck + racecheck over the Warp
# CUDA kernels), ops.{json,md,png} (benchmarks). Exit code: 1 if the check or a sanitizer failed.
set -uo pipefail
out=${1:?usage: gpu_ops.sh OUT_DIR}
mkdir -p "$out"
status=0
{ nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv; python3 -m twins_rt info; } \
  > "$out/info.txt" 2>&1
cat "$out/info.txt"
python3 -m twins_rt check --devices cuda,cpu --json "$out/check_cuda.json" --markdown "$out/check_cuda.md" \
  2> >(grep -v '^check:' >&2) || status=1
if command -v compute-sanitizer >/dev/null; then
  for tool in memcheck racecheck; do
    echo "== compute-sanitizer --tool $tool" >> "$out/sanitizer.txt"
    compute-sanitizer --tool "$tool" --error-exitcode 3 python3 benchmarks/sanitize_warp.py \
      >> "$out/sanitizer.txt" 2>&1 || { echo "$tool FAILED" >> "$out/sanitizer.txt"; status=1; }
  done
  tail -n 4 "$out/sanitizer.txt"
else
  echo "compute-sanitizer not found on this machine" | tee "$out/sanitizer.txt"
fi
python3 benchmarks/bench_ops.py --out "$out" ${BENCH_ARGS:-} || status=1
exit $status
