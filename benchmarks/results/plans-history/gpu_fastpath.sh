#!/usr/bin/env bash
# PARTs 4, s1 and s2 of benchmarks/gpu_fastpath.sh (no committed results folder holds their output).
# Kept as the record of what ran; not run from here (it sourced gpu_lib.sh as it was then:
# git show bb86864:benchmarks/gpu_lib.sh). The current plans: benchmarks/plans/*.toml.
# The fast-path issue's GPU measurements, each PART one time-boxed call:
#   PART=4 bash benchmarks/gpu_fastpath.sh "$OUT"   one short call: pairwise ops, eager training step, compiled batch 8
#   PART=s1 / PART=s2 (background jobs like session, BUDGET=760 each): one lease's half each:
#                                                   s1 measures before code changes (correctness, capture,
#                                                   op benchmarks, ncu, cuBLASDx, Tiny FPS, breakdown), s2
#                                                   after them (compiled FPS, backbones, tune, sanitizers)
# The preamble (setup, use_bundle, the device.txt torch line) was that of
# ../h100-2026-12-16-session2/gpu_fastpath.sh.
case "${PART:-1}" in
  4)  # a short lease: pairwise v2 timing, the eager training step with the batched set loss, compiled batch 8
    step 90 python3 benchmarks/bench_ops.py --runs 20 --groups pairwise --out "$work/ops-pairwise"
    step 90 python3 benchmarks/train_profile.py --backbone tiny --crop 512x256 --warmup 3 --measure 10 --batch-size 8 \
      --json "$work/train-profile-b8.json"
    step 330 $P profiles/tiny-640x320-compile.toml --no-reference --batch-sizes 8 --out "$work/profile-compile" ;;
  s1)  # the first of two leases: what session 4 built, measured before anything changes
    step 90 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
    step 60 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
    step 200 python3 benchmarks/bench_ops.py --runs 20 --out "$work/ops"
    step 120 ncu --clock-control none --profile-from-start off --section SpeedOfLight --section MemoryWorkloadAnalysis \
      --csv --log-file "$work/ncu.csv" python3 benchmarks/ncu_ops.py
    step 10 python3 benchmarks/ncu_ops.py --summarise "$work/ncu.csv" --out "$work/ncu.md"
    step 100 $P profiles/tiny-640x320.toml --out "$work/profile-tiny"
    step 40 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320.toml --calls 3 --out "$work/bd-tiny-fp16.txt"
    step 120 "${MATHDX_ENV[@]}" python3 benchmarks/bench_ops.py --runs 20 --quick --backends warp --out "$work/ops-mathdx" ;;
  s2)  # the second lease: compiled FPS, backbones, breakdowns, sanitizers, tune (BUDGET cuts from the end)
    step 90 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
    step 330 $P profiles/tiny-640x320-compile.toml --no-reference --batch-sizes 8 --out "$work/profile-compile"
    step 240 $P profiles/large-640x320-compile.toml --no-reference --out "$work/profile-large-compile"
    step 70 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph"
    step 120 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320-compile.toml --calls 3 --out "$work/bd-tiny-compile.txt"
    step 120 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320-compile.toml --batch 8 --calls 2 --out "$work/bd-tiny-compile-b8.txt"
    step 60 compute-sanitizer --tool memcheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/memcheck.txt" 2>&1
    racecheck 60
    step 150 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune" ;;
  *) echo "PART must be 4, s1 or s2" >&2; exit 2 ;;
esac
finish
