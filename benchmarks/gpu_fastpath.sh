#!/usr/bin/env bash
# The device session's job, the entry benchmarks/README.md gives: plan benchmarks/plans/$PART.toml
# through benchmarks/run_plan.py, results in OUT_DIR (OUT_DIR/results.tar.gz after every step).
#   PART=session BUDGET=1500 bash benchmarks/gpu_fastpath.sh OUT_DIR   a whole lease, under gpu_bg.sh
#   PART=s0 BUDGET=300-670 bash benchmarks/gpu_fastpath.sh OUT_DIR     one short lease
# PART names any plan in benchmarks/plans/; BUDGET (seconds, default 540: one call) is the whole
# job's, skipping steps from the end. The plans this script ran before (PART=1-4, s1, s2) are
# kept beside the results they produced (benchmarks/results/*/gpu_fastpath.sh).
# RUNNER_PYTHON: the interpreter of the runner itself (default python3; tests stub python3).
set -uo pipefail
here=$(dirname "$0")
out=${1:?usage: PART=session|s0 [BUDGET=S] gpu_fastpath.sh OUT_DIR}
plan=$here/plans/${PART:-}.toml
if [ -z "${PART:-}" ] || [ ! -f "$plan" ]; then
  echo "gpu_fastpath.sh: PART must name a plan in $here/plans/ ($(cd "$here/plans" && ls ./*.toml | sed 's|^\./||; s|\.toml$||' | tr '\n' ' ')), got '${PART:-}'" >&2
  exit 2
fi
exec "${RUNNER_PYTHON:-python3}" "$here/run_plan.py" "$plan" "$out" --budget "${BUDGET:-540}"
