# Shared by benchmarks/gpu_*.sh: $work holds the results, archived after every step into
# $out/results.tar.gz, so whatever finished comes back even if the call is cut short.
pack() { tar -C "$work" -czf "$out/results.tar.gz" . ; }
step() { local t=$1; shift; echo "== [$(date +%T)] $* (limit ${t}s)"; timeout "$t" "$@"; echo "== rc=$? [$(date +%T)]"; pack; }
