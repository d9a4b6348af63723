#!/usr/bin/env bash
# Issue 4's GPU run, ready for a session with device time: a Tiny model (stereo + semantic)
# trained on SyntheticScenes, held-out metrics (the "val" split renders other scenes)
# before and after, the loss curve. After gpu-setup.sh install and source /tmp/twins-env.sh:
#   STEPS=3000 bash benchmarks/gpu_train.sh "$OUT"
# The trained checkpoint stays on the machine (too large to return); the archive holds
# metrics.json of both evaluations, log.jsonl, loss_curve.png and the pictures.
set -uo pipefail
out=${1:?usage: gpu_train.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
ckpt=/tmp/twins-train
EVAL="python3 -m twins_rt eval --split val --max-samples ${EVAL_SAMPLES:-64} --pictures 4 --device cuda"
step 90 $EVAL --backbone tiny --out "$work/eval-untrained"
step ${T_TRAIN:-420} python3 -m twins_rt train --backbone tiny --steps "${STEPS:-3000}" --batch-size "${BATCH:-4}" \
  --log-interval 50 --checkpoint-interval 500 --no-progress --out "$ckpt"
cp "$ckpt"/log.jsonl "$ckpt"/loss_curve.png "$work"/ 2>/dev/null
pack
step 90 $EVAL --checkpoint "$ckpt/checkpoint_last.pt" --out "$work/eval-trained"
