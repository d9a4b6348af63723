#!/usr/bin/env bash
# GPU call A of a session (about 9 minutes; after gpu-setup.sh install, source /tmp/twins-env.sh):
#   bash benchmarks/gpu_capture_train.sh "$OUT"
# 1. capture_probe: every op alone and the Tiny profile under CUDA-graph capture (this also
#    builds the Warp CUDA modules, so the steps after it start warm);
# 2. issue 4's training run in the background (untimed work: it may share the GPU), with
#    held-out metrics before and after, while the foreground runs
# 3. the CUDA correctness matrix and compute-sanitizer racecheck (correctness, not timing).
# Timing belongs to gpu_timing.sh, which runs alone.
set -uo pipefail
out=${1:?usage: gpu_capture_train.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$work/device.txt"
step 150 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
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
