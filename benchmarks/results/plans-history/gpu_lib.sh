# Shared by benchmarks/gpu_*.sh: $work holds the results, archived after every step into
# $out/results.tar.gz, so whatever finished comes back even if the call is cut short.
pack() { tar -C "$work" -czf "$out/results.tar.gz.part" . && mv -f "$out/results.tar.gz.part" "$out/results.tar.gz"; }  # whole or not at all
# BUDGET (seconds, optional): the whole script's limit. Each step's limit is cut to what is
# left of it, and a step with < 20 s left is skipped. Without BUDGET, limits are as written.
end=$((SECONDS + ${BUDGET:-1000000}))
cap() { local want=$1 left=$((end - SECONDS - 5)); [ "$left" -lt 20 ] && { echo "== skipped (budget): $*" >&2; return 1; }; echo $(( want < left ? want : left )); }
# every step's output also goes to $work/steps.log, so it comes back even when the call's tail is cut
step() {  # sets $last_rc (0 for a step skipped for budget)
  local t rc; last_rc=0; t=$(cap "$@") || return 0; shift
  echo "== [$(date +%T)] $* (limit ${t}s)" | tee -a "$work/steps.log"
  # -k: a tool that defers SIGTERM (compute-sanitizer, ncu) is killed 15 s past its limit
  timeout -k 15 "$t" "$@" 2>&1 | tee -a "$work/steps.log"; rc=${PIPESTATUS[0]}
  echo "== rc=$rc [$(date +%T)]" | tee -a "$work/steps.log"; last_rc=$rc; pack
}

# setup OUT: $out, $work (= OUT/r), the card's name in device.txt, $P (the profile command)
setup() {
  out=$1; work=$out/r; mkdir -p "$work"
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$work/device.txt"
  P="python3 -m twins_rt profile --runs 20 --warmup 3"
  # torch.compile's cache in a known place, restored from / saved for other leases (compile_cache.sh)
  export TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-/tmp/twins-inductor}
}

# use_bundle: unpack the carried .device/kernel-bundle-sm90[-mathdx].tar.xz (once each) and use the
# plain one (TWINS_RT_KERNEL_BUNDLE); a step runs with the mathdx one through $MATHDX_ENV
use_bundle() {
  local b
  for b in kernel-bundle-sm90 kernel-bundle-sm90-mathdx kernel-bundle-sm90-b256; do
    if [ -f ".device/$b.tar.xz" ] && [ ! -d ".device/$b" ]; then tar -C .device -xJf ".device/$b.tar.xz"; fi
  done
  if [ -d .device/kernel-bundle-sm90 ]; then export TWINS_RT_KERNEL_BUNDLE=$PWD/.device/kernel-bundle-sm90; fi
  # a carried compile cache (an earlier lease's $OUT/compile-cache.tar.xz) is unpacked once
  if [ -f .device/compile-cache.tar.xz ]; then
    bash "$(dirname "${BASH_SOURCE[0]}")/compile_cache.sh" restore .device/compile-cache.tar.xz 2>&1 | tee -a "$work/steps.log"
  fi
  # the tile modules at 256 threads a block (TWINS_RT_TILE_BLOCK_DIM; their own bundle)
  TILE256_ENV=(env TWINS_RT_TILE_BLOCK_DIM=256)
  if [ -d .device/kernel-bundle-sm90-b256 ]; then
    TILE256_ENV+=("TWINS_RT_KERNEL_BUNDLE=$PWD/.device/kernel-bundle-sm90-b256:${TWINS_RT_KERNEL_BUNDLE:-}")
  fi
  MATHDX_ENV=(env TWINS_RT_WARP_MATHDX=1)
  if [ -d .device/kernel-bundle-sm90-mathdx ]; then
    MATHDX_ENV+=("TWINS_RT_KERNEL_BUNDLE=$PWD/.device/kernel-bundle-sm90-mathdx:${TWINS_RT_KERNEL_BUNDLE:-}")
  fi
}

# train_bg SECONDS EVAL_LIMIT EVAL_SAMPLES: issue 4's run in the background (Tiny, stereo +
# semantic, SyntheticScenes): held-out metrics before and after a SECONDS-long training run
# (a --max-minutes budget, so it ends with a checkpoint and the curve); log in train.log.
# Sets $bg to its pid, or to nothing when SECONDS < 30 (skipped).
train_bg() {
  local secs=$1 eval_limit=$2 ckpt=/tmp/twins-train
  local eval="python3 -m twins_rt eval --split val --max-samples $3 --pictures 4 --device cuda"
  bg=
  if [ "$secs" -lt 30 ]; then echo "== training skipped (budget)"; return 0; fi
  (
    timeout "$eval_limit" $eval --backbone tiny --out "$work/eval-untrained"; echo "eval-untrained rc=$?"
    timeout $((secs + 30)) python3 -m twins_rt train --backbone tiny --steps 20000 \
      --max-minutes "$(awk "BEGIN { print $secs / 60 }")" \
      --batch-size "${BATCH:-4}" --log-interval 25 --checkpoint-interval 500 --no-progress --out "$ckpt"
    echo "train rc=$?"
    cp "$ckpt"/log.jsonl "$ckpt"/loss_curve.png "$work"/
    timeout "$eval_limit" $eval --checkpoint "$ckpt/checkpoint_last.pt" --out "$work/eval-trained"; echo "eval-trained rc=$?"
  ) > "$work/train.log" 2>&1 &
  bg=$!
}

# correctness CHECK_LIMIT RACE_LIMIT: issue 2's CUDA matrix, then racecheck over the Warp kernels
correctness() {
  step "$1" python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
  step "$2" compute-sanitizer --tool racecheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/racecheck.txt" 2>&1
  tail -4 "$work/racecheck.txt"
}

# racecheck LIMIT: compute-sanitizer racecheck over benchmarks/sanitize_warp.py (racecheck.txt). The
# whole-process run aborted on the H100 (rc 134, "terminate called without an active exception",
# inside the tool while it also instrumented torch's own kernels), so an abort is followed by a
# run restricted to Warp's kernels (their CUDA names contain "cuda_kernel_": --kernel-name kns=),
# written to racecheck-warp.txt.
racecheck() {
  compute-sanitizer --version > "$work/sanitizer-version.txt" 2>&1
  step "$1" compute-sanitizer --tool racecheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/racecheck.txt" 2>&1
  # a crash of the tool (signal exit >= 128; not 124 / 137, the step's own timeout), not a finding (3)
  if [ "$last_rc" -ge 128 ] && [ "$last_rc" -ne 137 ]; then
    step "$1" compute-sanitizer --tool racecheck --error-exitcode 3 --kernel-name kns=cuda_kernel_ \
      python3 benchmarks/sanitize_warp.py > "$work/racecheck-warp.txt" 2>&1
  fi
  grep -h "SUMMARY\|hazard\|rc=" "$work"/racecheck*.txt | tail -n 6
}

# finish: wait for train_bg, archive, show what came out
finish() {
  if [ -n "${bg:-}" ]; then wait "$bg"; tail -20 "$work/train.log"; fi
  pack
  # this run's compile cache for the next lease ($OUT/compile-cache.tar.xz, when it packs small enough)
  # packing is time-boxed to what is left of BUDGET (skipped under 20 s): the results are already packed
  local pack_s
  if [ -d "$TORCHINDUCTOR_CACHE_DIR" ] && pack_s=$(cap 180 compile-cache save); then
    PACK_S=$pack_s bash "$(dirname "${BASH_SOURCE[0]}")/compile_cache.sh" save "$out/compile-cache.tar.xz" 2>&1 | tee -a "$work/steps.log"
    pack
  fi
  ls -R "$work" | head -60
}
