#!/usr/bin/env bash
# Kept as the record of an earlier plan; not run any more. The current plans: benchmarks/plans/*.toml.
# For a session left with ~15 minutes of device time: the essentials of gpu_timing.sh and
# gpu_correct_train.sh in one call (about 9 minutes), timed steps first and alone, then the
# untimed ones side by side; a second short call (PART=2) does the breakdown and the tuning.
#   bash benchmarks/gpu_short.sh "$OUT"            PART=2 bash benchmarks/gpu_short.sh "$OUT"
# PART=min: only the capture probe and the Tiny profile (about 3 minutes).
# BUDGET (s, default 540): the call's limit; step limits and the training length fit into it.
set -uo pipefail
BUDGET=${BUDGET:-540}
. "$(dirname "$0")/gpu_lib.sh"
setup "${1:?usage: gpu_short.sh OUT_DIR}"
case "${PART:-1}" in
  min)  # does capture work, and Tiny's fast path against fp32 eager
    step 100 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
    step 90 $P profiles/tiny-640x320.toml --out "$work/profiles" ;;
  2)
    step 50 python3 benchmarks/profiler_breakdown.py profiles/large-640x320.toml --calls 3 --out "$work/breakdown-large.txt"
    step 100 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune" ;;
  1)
    step 100 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
    step 130 $P profiles/tiny-640x320.toml profiles/large-640x320.toml --batch-sizes 4,8 --out "$work/profiles"
    step 70 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph"
    train_s=$(( end - SECONDS - 125 )); [ "$train_s" -gt 150 ] && train_s=150  # 2 evals + start-up
    train_bg "$train_s" 40 "${EVAL_SAMPLES:-24}"
    correctness 140 60 ;;
  *) echo "gpu_short.sh: PART must be 1, 2 or min, got ${PART}" >&2; exit 2 ;;
esac
finish
