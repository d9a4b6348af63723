#!/usr/bin/env bash
# Kept as the record of an earlier plan; not run any more. The current plans: benchmarks/plans/*.toml.
# GPU call B of a session, right after gpu_timing.sh on the same warm machine (source
# /tmp/twins-env.sh first):   bash benchmarks/gpu_correct_train.sh "$OUT"     (about 6 minutes)
# Untimed work only, so it may share the GPU: issue 4's training run in the background (held-
# out metrics before and after, the loss curve; TRAIN_MINUTES, default 4) while the foreground
# runs issue 2's CUDA correctness matrix and compute-sanitizer racecheck.
set -uo pipefail
. "$(dirname "$0")/gpu_lib.sh"
setup "${1:?usage: gpu_correct_train.sh OUT_DIR}"
train_bg "$(awk "BEGIN { print int(${TRAIN_MINUTES:-4} * 60) }")" 50 "${EVAL_SAMPLES:-32}"
correctness 170 100
finish
