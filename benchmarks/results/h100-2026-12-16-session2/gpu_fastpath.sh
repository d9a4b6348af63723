#!/usr/bin/env bash
# PARTs 1-3 of benchmarks/gpu_fastpath.sh: what produced part1/, part2/ and part3/ here.
# Kept as the record of what ran; not run from here (it sourced gpu_lib.sh as it was then:
# git show bb86864:benchmarks/gpu_lib.sh). The current plans: benchmarks/plans/*.toml.
# The fast-path issue's GPU measurements, each PART one time-boxed call:
#   PART=1 bash benchmarks/gpu_fastpath.sh "$OUT"   autocast parity, CUDA correctness, capture,
#                                                   Tiny / Large fast path vs fp32 eager, compile,
#                                                   breakdown, backbones
#   PART=2 bash benchmarks/gpu_fastpath.sh "$OUT"   cold start with / without the kernel bundle,
#                                                   tuning, op benchmarks, sanitizers
#   PART=3 bash benchmarks/gpu_fastpath.sh "$OUT"   training-step profile (issue 13), compile profile
# Kernel bundle: .device/kernel-bundle-sm90.tar.xz (carried) is unpacked and used when present.
# Every step is time-boxed (BUDGET, default 540 s per call) and results are packed after each,
# so one failing step neither hides nor stops the others.
set -uo pipefail
BUDGET=${BUDGET:-540}
. "$(dirname "$0")/gpu_lib.sh"
setup "${1:?usage: gpu_fastpath.sh OUT_DIR}"
use_bundle
python3 -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name())" | tee -a "$work/device.txt"
case "${PART:-1}" in
  1)  # in priority order: a short call still brings the essentials
    step 40 python3 benchmarks/autocast_parity.py --out "$work/autocast_parity.json"
    step 100 $P profiles/tiny-640x320.toml --out "$work/profile-tiny"
    step 80 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
    step 150 $P profiles/tiny-640x320-compile.toml --no-reference --out "$work/profile-compile"
    step 100 $P profiles/large-640x320.toml --batch-sizes 8 --out "$work/profile-large"
    step 60 $P profiles/tiny-640x320.toml --no-reference --batch-sizes 8 --out "$work/profile-tiny-b8"
    step 60 python3 benchmarks/cold_start.py --device cuda --bundle .device/kernel-bundle-sm90 --modules fused,linear_attention --out "$work/cold_start.json"
    step 40 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320.toml --calls 3 --out "$work/bd-tiny-fp16.txt"
    step 50 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
    step 70 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph" ;;
  2)
    step 150 python3 benchmarks/cold_start.py --device cuda --bundle .device/kernel-bundle-sm90 --out "$work/cold_start_all.json"
    step 150 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune"
    step 120 python3 benchmarks/bench_ops.py --runs 20 --out "$work/ops"
    step 60 compute-sanitizer --tool memcheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/memcheck.txt" 2>&1
    step 60 compute-sanitizer --tool racecheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/racecheck.txt" 2>&1
    tail -5 "$work/memcheck.txt" "$work/racecheck.txt" ;;
  3)  # issue 13's training profile (Tiny, 512x256, bf16 autocast), then the compile profile that PART=1 cut
    T="python3 benchmarks/train_profile.py --backbone tiny --crop 512x256 --warmup 3 --measure 10"
    step 90 $T --batch-size 2 --workers 0 --json "$work/train-profile-b2-w0.json"
    step 90 $T --batch-size 2 --json "$work/train-profile-b2.json" --torch-profile "$work/train-torch-b2.txt"
    step 120 $T --batch-size 8 --json "$work/train-profile-b8.json"
    step 300 $T --batch-size 8 --compile --json "$work/train-profile-b8-compile.json"
    step 300 $P profiles/tiny-640x320-compile.toml --no-reference --batch-sizes 8 --out "$work/profile-compile" ;;
  *) echo "PART must be 1, 2 or 3" >&2; exit 2 ;;
esac
finish
