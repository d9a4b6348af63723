#!/usr/bin/env bash
# GPU call B of a session, right after gpu_timing.sh on the same warm machine (source
# /tmp/twins-env.sh first):   bash benchmarks/gpu_correct_train.sh "$OUT"     (about 6 minutes)
# Untimed work only, so it may share the GPU: issue 4's training run in the background (held-
# out metrics before and after, the loss curve) while the foreground runs issue 2's CUDA
# correctness matrix and compute-sanitizer racecheck.
set -uo pipefail
out=${1:?usage: gpu_correct_train.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$work/device.txt"
ckpt=/tmp/twins-train
EVAL="python3 -m twins_rt eval --split val --max-samples ${EVAL_SAMPLES:-32} --pictures 4 --device cuda"
(
  timeout 50 $EVAL --backbone tiny --out "$work/eval-untrained"; echo "eval-untrained rc=$?"
  timeout 270 python3 -m twins_rt train --backbone tiny --steps 20000 --max-minutes "${TRAIN_MINUTES:-4}" \
    --batch-size "${BATCH:-4}" --log-interval 25 --checkpoint-interval 500 --no-progress --out "$ckpt"
  echo "train rc=$?"
  cp "$ckpt"/log.jsonl "$ckpt"/loss_curve.png "$work"/
  timeout 50 $EVAL --checkpoint "$ckpt/checkpoint_last.pt" --out "$work/eval-trained"; echo "eval-trained rc=$?"
) > "$work/train.log" 2>&1 &
bg=$!
step 170 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
step 100 compute-sanitizer --tool racecheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/racecheck.txt" 2>&1
tail -5 "$work/racecheck.txt"
wait $bg
pack
tail -25 "$work/train.log"
ls -R "$work" | head -40
