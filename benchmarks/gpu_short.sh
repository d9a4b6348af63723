#!/usr/bin/env bash
# For a session left with ~15 minutes of device time: the essentials of gpu_timing.sh and
# gpu_correct_train.sh in one call (about 9 minutes), timed steps first and alone, then the
# untimed ones side by side; a second short call (PART=2) does the breakdown and the tuning.
#   bash benchmarks/gpu_short.sh "$OUT"            PART=2 bash benchmarks/gpu_short.sh "$OUT"
# PART=min: only the capture probe and the Tiny profile (about 3 minutes).
set -uo pipefail
out=${1:?usage: gpu_short.sh OUT_DIR}
work=$out/r
mkdir -p "$work"
. "$(dirname "$0")/gpu_lib.sh"
# BUDGET (s, default 540): each step's limit is cut to what is left, a step with < 20 s left is skipped
end=$((SECONDS + ${BUDGET:-540}))
cap() { local want=$1 left=$((end - SECONDS - 5)); [ "$left" -lt 20 ] && { echo "== skipped (budget): $*" >&2; return 1; }; echo $(( want < left ? want : left )); }
bstep() { local t; t=$(cap "$1") || return 0; shift; step "$t" "$@"; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$work/device.txt"
P="python3 -m twins_rt profile --runs 20 --warmup 3"
if [ "${PART:-1}" = min ]; then  # ~3 minutes: does capture work, and Tiny's fast path against fp32 eager
  bstep 100 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
  bstep 90 $P profiles/tiny-640x320.toml --out "$work/profiles"
  ls -R "$work" | head -30
  exit 0
fi
if [ "${PART:-1}" = 2 ]; then
  bstep 50 python3 benchmarks/profiler_breakdown.py profiles/large-640x320.toml --calls 3 --out "$work/breakdown-large.txt"
  bstep 100 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune"
  ls -R "$work" | head -30
  exit 0
fi
bstep 100 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
bstep 130 $P profiles/tiny-640x320.toml profiles/large-640x320.toml --batches 4,8 --out "$work/profiles"
bstep 70 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph"
ckpt=/tmp/twins-train
EVAL="python3 -m twins_rt eval --split val --max-samples ${EVAL_SAMPLES:-24} --pictures 4 --device cuda"
train_s=$(( end - SECONDS - 120 )); [ "$train_s" -gt 150 ] && train_s=150  # 2 evals + start-up
[ "$train_s" -ge 30 ] && (
  timeout 40 $EVAL --backbone tiny --out "$work/eval-untrained"; echo "eval-untrained rc=$?"
  timeout $((train_s + 25)) python3 -m twins_rt train --backbone tiny --steps 20000 \
    --max-minutes "$(python3 -c "print(${TRAIN_MINUTES:-$train_s/60})")" \
    --batch-size "${BATCH:-4}" --log-interval 25 --checkpoint-interval 500 --no-progress --out "$ckpt"
  echo "train rc=$?"
  cp "$ckpt"/log.jsonl "$ckpt"/loss_curve.png "$work"/
  timeout 40 $EVAL --checkpoint "$ckpt/checkpoint_last.pt" --out "$work/eval-trained"; echo "eval-trained rc=$?"
) > "$work/train.log" 2>&1 &
bg=$!; [ "$train_s" -ge 30 ] || { bg=; echo "== training skipped (budget)"; }
bstep 140 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
bstep 60 compute-sanitizer --tool racecheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/racecheck.txt" 2>&1
tail -4 "$work/racecheck.txt"
[ -n "$bg" ] && wait $bg
pack
tail -20 "$work/train.log"
ls -R "$work" | head -40
