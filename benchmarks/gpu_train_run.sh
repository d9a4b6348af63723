#!/usr/bin/env bash
# The GPU training run (>= 20 minutes, held-out metrics before and after, the loss curve,
# then a semi-supervised continuation) in three calls on ONE warm machine, each under the
# 600 s call limit; the run continues with --resume from the checkpoint the previous call left
# in $RUN (the machine's /tmp lives as long as it stays warm: issue the next call within 30 s).
#   STAGE=1 bash benchmarks/gpu_train_run.sh "$OUT"   eval untrained, train MIN1 minutes (fresh)
#   STAGE=2 bash benchmarks/gpu_train_run.sh "$OUT"   train MIN2 more minutes (--resume)
#   STAGE=3 bash benchmarks/gpu_train_run.sh "$OUT"   train MIN3 more, eval trained, semi SEMI_MIN, eval semi
#   STAGE=all ...                                   all of it in one process: eval untrained, train MIN
#                                                     (default 20.2) minutes, eval, semi, eval; longer than
#                                                     one call, so run it with benchmarks/gpu_bg.sh
# Defaults: Tiny, stereo + semantic, SyntheticScenes at the paper's 512x256 crops, batch 8, bf16
# autocast, workers auto, COMPILE_ARGS=--compile (the student through torch.compile; empty:
# eager); MIN1=7 MIN2=8.5 MIN3=4.5 SEMI_MIN=2 (20 minutes supervised, the first ~5 of them the
# first-step compile; later stages hit the inductor cache: on the CPU a second process compiled
# the same training graph in 14 s instead of 218 s). Each call stays under ~575 s after install.
# Stages 1 and 2 end with held-out metrics of their checkpoint: the machine's /tmp (and the
# checkpoint) is lost when it is taken back, as happened once before stage 3 (results/h100-2026-12-16-session3).
# A compiled run that fails (not a timeout) falls back to eager for the minutes left of its step, and every
# later step of the run, the semi continuation included, stays eager (marker $RUN-eager); it
# resumes from the last checkpoint when there is one. Stages 2 and 3 stop when $RUN has no
# checkpoint (a fresh machine): they never start a new model in its place.
# DEVICE, SCALE (train-only flags), MODEL (model flags of train and the untrained eval) and
# EVAL_SCALE (data flags of every eval) let the same script run small on the CPU.
set -uo pipefail
# the script's limit: one call's for STAGE 1-3; for STAGE=all the run's own length (MIN minutes
# of training, the semi continuation, five evals and start-up slack)
if [ "${STAGE:-1}" = all ]; then
  BUDGET=${BUDGET:-$(awk "BEGIN { print int((${MIN:-20.2} + ${SEMI_MIN:-2}) * 60) + 600 }")}
else
  BUDGET=${BUDGET:-590}
fi
. "$(dirname "$0")/gpu_lib.sh"
setup "${1:?usage: STAGE=1|2|3|all gpu_train_run.sh OUT_DIR}"
use_bundle
RUN=${RUN:-/tmp/twins-train-run}
SEMI=${SEMI:-/tmp/twins-train-semi}
DEVICE=${DEVICE:-cuda}
COMPILE_ARGS=${COMPILE_ARGS---compile}
EVAL_N=${EVAL_N:-32}
read -r -a SCALE <<< "${SCALE:---batch-size 8 --crop 512x256}"
read -r -a MODEL <<< "${MODEL:---backbone tiny}"
read -r -a EVAL_SCALE <<< "${EVAL_SCALE:---data-opt size=[256,512]}"
TRAIN=(python3 -m twins_rt train "${MODEL[@]}" "${SCALE[@]}" --device "$DEVICE" --steps 1000000 --log-interval 25
       --checkpoint-interval 200 --no-progress)
EVAL=(python3 -m twins_rt eval --split val --max-samples "$EVAL_N" --pictures 4 --device "$DEVICE" --no-progress
      "${EVAL_SCALE[@]}")
lim() { awk "BEGIN { print int($1 * 60) + $2 }"; }  # a step's limit: MINUTES plus slack seconds
keep() { cp "$RUN"/log.jsonl "$RUN"/loss_curve.png "$work"/ 2>/dev/null; [ -d "$SEMI" ] && mkdir -p "$work/semi" &&
         cp "$SEMI"/log.jsonl "$SEMI"/loss_curve.png "$work"/semi/ 2>/dev/null; pack; }
# train_for DIR MINUTES FRESH...: DIR's run for MINUTES, resumed from DIR's checkpoint when it
# has one, else started with FRESH; compiled unless the run fell back to eager before
train_for() {
  local dir=$1 minutes=$2 start=$SECONDS left; shift 2
  compile=(); [ -n "${COMPILE_ARGS:-}" ] && [ ! -e "$RUN-eager" ] && read -r -a compile <<< "$COMPILE_ARGS"
  _train_once "$dir" "$minutes" "$@"
  # a timeout (124: the step's limit) is not a compile failure: the next stage resumes compiled
  if [ "$last_rc" != 0 ] && [ "$last_rc" != 124 ] && [ ${#compile[@]} -gt 0 ]; then
    echo "== compiled training failed (rc=$last_rc): eager from here on, semi included" | tee -a "$work/steps.log"
    touch "$RUN-eager"
    compile=()
    left=$(awk "BEGIN { print $minutes - ($SECONDS - $start) / 60 }")
    if awk "BEGIN { exit !($left >= 0.5) }"; then _train_once "$dir" "$left" "$@"; fi
  fi
}
# _train_once DIR MINUTES FRESH...: one train process (with $compile), resuming when DIR has a checkpoint
_train_once() {
  local dir=$1 minutes=$2; shift 2
  local start=("$@")
  if [ -f "$dir/checkpoint_last.pt" ]; then
    start=(--resume "$dir/checkpoint_last.pt")
    [ "$dir" = "$SEMI" ] && start=(--mode semi --no-geometry-labels "${start[@]}")
  fi
  step "$(lim "$minutes" 120)" "${TRAIN[@]}" --max-minutes "$minutes" "${start[@]}" "${compile[@]}" --out "$dir"
}
need_checkpoint() {
  if [ ! -f "$RUN/checkpoint_last.pt" ]; then
    echo "gpu_train_run.sh: STAGE=${STAGE} needs $RUN/checkpoint_last.pt from the stage before; this machine has none (a fresh machine?): run STAGE=1" | tee -a "$work/steps.log" >&2
    pack; exit 3
  fi
}
# fresh: a new run (nothing of an earlier one left), starting with the untrained model's metrics
fresh() { rm -rf "$RUN" "$RUN-eager" "$SEMI"; step 90 "${EVAL[@]}" "${MODEL[@]}" --out "$work/eval-untrained"; }
after() { keep; step 90 "${EVAL[@]}" --checkpoint "$RUN/checkpoint_last.pt" --out "$work/$1"; }
# semi: the semi-supervised continuation from the supervised checkpoint, its student / teacher metrics
semi() {
  train_for "$SEMI" "${SEMI_MIN:-2}" --mode semi --init "$RUN/checkpoint_last.pt" --no-geometry-labels --overwrite
  keep
  step 60 "${EVAL[@]}" --checkpoint "$SEMI/checkpoint_last.pt" --geometry-labels --out "$work/eval-semi-student"
  step 60 "${EVAL[@]}" --checkpoint "$SEMI/checkpoint_last.pt" --teacher --geometry-labels --out "$work/eval-semi-teacher"
}
case "${STAGE:-1}" in
  1)
    fresh
    train_for "$RUN" "${MIN1:-7}" --overwrite
    after eval-after-stage1 ;;
  2)
    need_checkpoint
    train_for "$RUN" "${MIN2:-8.5}"
    after eval-after-stage2 ;;
  3)
    need_checkpoint
    train_for "$RUN" "${MIN3:-4.5}"
    after eval-trained
    semi ;;
  all)  # one process for the whole run (MIN minutes supervised), e.g. in the background: gpu_bg.sh
    fresh
    train_for "$RUN" "${MIN:-20.2}" --overwrite
    after eval-trained
    semi ;;
  *) echo "gpu_train_run.sh: STAGE must be 1, 2, 3 or all, got ${STAGE}" >&2; exit 2 ;;
esac
finish
