#!/usr/bin/env bash
# A job longer than one device call (10 minutes): started in its own process session (setsid),
# it outlives the call that started it and runs on while the machine stays held; every later
# call (within the 30 s the machine stays warm) waits on it and brings back what it has so far.
#   gpu_bg.sh start OUT CMD...   copy the source tree to $BG/src, start `CMD... $BG/out` there
#                                (CMD takes its output folder last, like the gpu_*.sh scripts),
#                                then wait as below
#   gpu_bg.sh wait OUT           wait until the job ends or WAIT seconds pass (default 560)
# Both leave in OUT the job's $BG/out/results.tar.gz (refreshed every 15 s, so a call cut short
# still returns it), the tail of its log (bg.log), the job's compile-cache.tar.xz when it wrote one
# (compile_cache.sh) and, once it has ended, its exit status (rc).
# Exit status: the job's once it has ended; 75 while it still runs; 3 when there is no job (or
# it vanished without a status); 2 for bad arguments or a job already running at `start`.
# The job runs from a copy of the tree, so a later call's re-sent working tree cannot change
# files under it; it inherits the environment (source /tmp/twins-env.sh before `start`).
set -uo pipefail
BG=${BG:-/tmp/twins-bg}
WAIT=${WAIT:-560}
POLL=${POLL:-15}  # seconds between refreshes of OUT while waiting
cmd=${1:-}; out=${2:?usage: gpu_bg.sh start OUT CMD... | gpu_bg.sh wait OUT}; shift 2
mkdir -p "$out" && out=$(cd "$out" && pwd)
bring() {
  [ -f "$BG/out/results.tar.gz" ] && cp "$BG/out/results.tar.gz" "$out/"
  [ -f "$BG/log" ] && tail -c 200000 "$BG/log" > "$out/bg.log"
  [ -f "$BG/out/compile-cache.tar.xz" ] && cp "$BG/out/compile-cache.tar.xz" "$out/"
  [ -f "$BG/rc" ] && cp "$BG/rc" "$out/rc"
  return 0
}
case "$cmd" in
  start)
    [ $# -gt 0 ] || { echo "gpu_bg.sh start: no command given" >&2; exit 2; }
    if [ -f "$BG/pid" ] && [ ! -f "$BG/rc" ] && kill -0 "$(cat "$BG/pid")" 2>/dev/null; then
      echo "gpu_bg.sh start: a job is still running (pid $(cat "$BG/pid")): wait on it" >&2; exit 2
    fi
    rm -rf "$BG" && mkdir -p "$BG/src" "$BG/out"
    tar --exclude=./.device/a --exclude=./.device/b --exclude=./.git -cf - . | tar -C "$BG/src" -xf -
    export PYTHONPATH="$BG/src${PYTHONPATH:+:$PYTHONPATH}"
    # the job's own bash (the new session's leader) writes its pid: the one that outlives the call
    (cd "$BG/src" || exit 2
     exec setsid bash -c 'echo $$ > "$0/pid"; "$@" "$0/out"; echo $? > "$0/rc"' "$BG" "$@" > "$BG/log" 2>&1 < /dev/null) &
    for _ in $(seq 50); do [ -s "$BG/pid" ] && break; sleep 0.1; done
    [ -s "$BG/pid" ] || { echo "gpu_bg.sh start: the job did not start (no $BG/pid after 5 s)" >&2; exit 2; }
    echo "gpu_bg.sh: started pid $(cat "$BG/pid"): $*" ;;
  wait)
    [ -f "$BG/pid" ] || { echo "gpu_bg.sh wait: no job on this machine ($BG/pid missing: a fresh machine?)" >&2; exit 3; } ;;
  *) echo "gpu_bg.sh: the first argument must be start or wait, got '${cmd}'" >&2; exit 2 ;;
esac
limit=$((SECONDS + WAIT))
while [ ! -f "$BG/rc" ] && [ "$SECONDS" -lt "$limit" ]; do
  left=$((limit - SECONDS)); sleep $((left < POLL ? left : POLL)); bring
done
bring
tail -5 "$BG/log"
if [ -f "$BG/rc" ]; then echo "gpu_bg.sh: job ended, rc=$(cat "$BG/rc")"; exit "$(cat "$BG/rc")"; fi
if ! kill -0 "$(cat "$BG/pid")" 2>/dev/null; then
  echo "gpu_bg.sh: the job (pid $(cat "$BG/pid")) is gone without an exit status (killed?)" >&2; exit 3
fi
echo "gpu_bg.sh: job still running after ${WAIT}s: call wait again within 30 s"
exit 75
