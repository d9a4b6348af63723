# For benchmarks/gpu_train_run.sh (a staged run with its own control flow, not a plan; the plans in
# benchmarks/plans/ run through run_plan.py, which does the same in Python): $work holds the
# results, archived after every step into $out/results.tar.gz, so whatever finished comes back
# even if the call is cut short.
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

# use_bundle: unpack the carried .device/kernel-bundle-sm90[-mathdx|-b256].tar.xz (once each) and use
# the plain one (TWINS_RT_KERNEL_BUNDLE)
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
}

# finish: archive, show what came out
finish() {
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
