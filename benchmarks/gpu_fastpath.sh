#!/usr/bin/env bash
# The fast-path issue's GPU measurements, in two time-boxed calls on one warm machine:
#   PART=1 bash benchmarks/gpu_fastpath.sh "$OUT"   autocast parity, CUDA correctness, capture,
#                                                   Tiny / Large fast path vs fp32 eager, compile,
#                                                   breakdown, backbones
#   PART=2 bash benchmarks/gpu_fastpath.sh "$OUT"   cold start with / without the kernel bundle,
#                                                   tuning, op benchmarks, sanitizers
#   PART=3 bash benchmarks/gpu_fastpath.sh "$OUT"   training-step profile (issue 13), compile profile
#   PART=4 bash benchmarks/gpu_fastpath.sh "$OUT"   one short call: pairwise ops, eager training step, compiled batch 8
#   PART=s0 (BUDGET=300-670): one short lease: check, the Warp op tables, compiled Tiny batch 1 vs fp32 eager,
#                                                   then compiled in regions
#   PART=s1 / PART=s2 (background jobs like session, BUDGET=760 each): one lease's half each:
#                                                   s1 measures before code changes (correctness, capture,
#                                                   op benchmarks, ncu, cuBLASDx, Tiny FPS, breakdown), s2
#                                                   after them (compiled FPS, backbones, tune, sanitizers)
#   PART=session ...                               issues 9 and 10 for a whole lease in ONE background job
#                                                   (benchmarks/gpu_bg.sh start $OUT env PART=session
#                                                   BUDGET=1500 bash benchmarks/gpu_fastpath.sh), in priority
#                                                   order: CUDA correctness and capture of the recorded Warp
#                                                   launches first, op benchmarks (eager + CUDA graph; the
#                                                   tile kernels also at 256 threads), FPS (Tiny fp32 vs fp16
#                                                   graph, compiled Tiny b1/b8 whole and in regions), tune of
#                                                   the compiled profile (fused lookup, channels-last, cuDNN
#                                                   search, regions, freezing) and
#                                                   its pick at b1/b8, ncu, compiled breakdowns, cuDNN search
#                                                   A/B, sanitizers, cuBLASDx, compiled Large, A/B (plain
#                                                   launches, scalar pairwise), backbones, eager tune, cold
#                                                   compile time (whole forward vs regions)
# Kernel bundle: .device/kernel-bundle-sm90.tar.xz (carried) is unpacked and used when present.
# Every step is time-boxed (BUDGET, default 540 s per call) and results are packed after each,
# so one failing step neither hides nor stops the others.
set -uo pipefail
BUDGET=${BUDGET:-540}
. "$(dirname "$0")/gpu_lib.sh"
setup "${1:?usage: gpu_fastpath.sh OUT_DIR}"
use_bundle
python3 -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name())" | tee -a "$work/device.txt"
case "${PART:-1}" in
  1)  # in priority order: a short call still brings the essentials
    step 40 python3 benchmarks/autocast_parity.py --out "$work/autocast_parity.json"
    step 100 $P profiles/tiny-640x320.toml --out "$work/profile-tiny"
    step 80 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
    step 150 $P profiles/tiny-640x320-compile.toml --no-reference --out "$work/profile-compile"
    step 100 $P profiles/large-640x320.toml --batch-sizes 8 --out "$work/profile-large"
    step 60 $P profiles/tiny-640x320.toml --no-reference --batch-sizes 8 --out "$work/profile-tiny-b8"
    step 60 python3 benchmarks/cold_start.py --device cuda --bundle .device/kernel-bundle-sm90 --modules fused,linear_attention --out "$work/cold_start.json"
    step 40 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320.toml --calls 3 --out "$work/bd-tiny-fp16.txt"
    step 50 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
    step 70 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph" ;;
  2)
    step 150 python3 benchmarks/cold_start.py --device cuda --bundle .device/kernel-bundle-sm90 --out "$work/cold_start_all.json"
    step 150 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune"
    step 120 python3 benchmarks/bench_ops.py --runs 20 --out "$work/ops"
    step 60 compute-sanitizer --tool memcheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/memcheck.txt" 2>&1
    step 60 compute-sanitizer --tool racecheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/racecheck.txt" 2>&1
    tail -5 "$work/memcheck.txt" "$work/racecheck.txt" ;;
  3)  # issue 13's training profile (Tiny, 512x256, bf16 autocast), then the compile profile that PART=1 cut
    T="python3 benchmarks/train_profile.py --backbone tiny --crop 512x256 --warmup 3 --measure 10"
    step 90 $T --batch-size 2 --workers 0 --json "$work/train-profile-b2-w0.json"
    step 90 $T --batch-size 2 --json "$work/train-profile-b2.json" --torch-profile "$work/train-torch-b2.txt"
    step 120 $T --batch-size 8 --json "$work/train-profile-b8.json"
    step 300 $T --batch-size 8 --compile --json "$work/train-profile-b8-compile.json"
    step 300 $P profiles/tiny-640x320-compile.toml --no-reference --batch-sizes 8 --out "$work/profile-compile" ;;
  4)  # a short lease: pairwise v2 timing, the eager training step with the batched set loss, compiled batch 8
    step 90 python3 benchmarks/bench_ops.py --runs 20 --groups pairwise --out "$work/ops-pairwise"
    step 90 python3 benchmarks/train_profile.py --backbone tiny --crop 512x256 --warmup 3 --measure 10 --batch-size 8 \
      --json "$work/train-profile-b8.json"
    step 330 $P profiles/tiny-640x320-compile.toml --no-reference --batch-sizes 8 --out "$work/profile-compile" ;;
  s0)  # one short lease (~450-520 s of job): CUDA correctness of the kernels, the op tables (eager and
      # CUDA-graph), compiled Tiny FPS at batch 1 against fp32 eager
    step 80 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
    # (no --quick pass first: bench_ops writes its tables after every row, so a cut run keeps them)
    step 200 python3 benchmarks/bench_ops.py --runs 20 --backends warp --out "$work/ops"
    step 240 $P profiles/tiny-640x320-compile.toml --out "$work/profile-compile"
    step 150 $P profiles/tiny-640x320-compile-regions.toml --no-reference --out "$work/profile-compile-regions" ;;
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
  session)  # in priority order: BUDGET skips from the end
    step 90 python3 -m twins_rt check --devices cuda --json "$work/check_cuda.json" --markdown "$work/check_cuda.md"
    step 60 python3 benchmarks/capture_probe.py --out "$work/capture_probe.json" --profiles profiles/tiny-640x320.toml
    # session 6's eager path (one autograd.Function) has not run on CUDA before: when the
    # capture probe fails, probe the custom-op path and, if it passes, keep it for the rest
    if [ "$last_rc" -ne 0 ]; then
      export TWINS_RT_EAGER_CUSTOM_OP=1
      step 60 python3 benchmarks/capture_probe.py --out "$work/capture_probe-custom-op.json" --profiles profiles/tiny-640x320.toml
      if [ "$last_rc" -ne 0 ]; then unset TWINS_RT_EAGER_CUSTOM_OP; fi
      echo "== TWINS_RT_EAGER_CUSTOM_OP=${TWINS_RT_EAGER_CUSTOM_OP:-unset} for the remaining steps" | tee -a "$work/steps.log"
    fi
    step 200 python3 benchmarks/bench_ops.py --runs 20 --out "$work/ops"
    # the tile kernels at 256 threads a block (TWINS_RT_TILE_BLOCK_DIM): no register spills there
    # (kernel_resources.py), against the default 128 of the step above
    step 90 "${TILE256_ENV[@]}" python3 benchmarks/bench_ops.py --runs 20 --quick --groups corr,attention,pairwise \
      --backends warp --out "$work/ops-tile256"
    step 100 $P profiles/tiny-640x320.toml --out "$work/profile-tiny"
    step 330 $P profiles/tiny-640x320-compile.toml --no-reference --batch-sizes 8 --out "$work/profile-compile"
    # the bar: the same model with every op on torch, compiled and CUDA-graphed, in the same job
    step 330 $P profiles/tiny-640x320-compile-torch.toml --no-reference --batch-sizes 8 --out "$work/profile-compile-torch"
    # compiled regions (one refinement iteration compiled once): run time beside the whole-forward
    # compile above, and its shorter first call (steps.log times both steps)
    step 240 $P profiles/tiny-640x320-compile-regions.toml --no-reference --batch-sizes 8 --out "$work/profile-compile-regions"
    # issue 9's "tuned >= 4x over fp32 eager", from the compiled profile (the eager tune reached
    # 3.3x in session 2): the fused lookup off (the eager tune's pick), channels-last (never
    # compiled before; cuDNN's NCHW<->NHWC transposes were 1.6 ms of the eager forward), cuDNN's
    # search, compiled regions, inductor's freezing. Trials are written as they finish (a cut step keeps them)
    step 540 python3 -m twins_rt tune profiles/tiny-640x320-compile.toml --try-compile \
      --knobs cudnn_benchmark,fused_lookup,channels_last,compile_regions,compile_freezing --passes 1 --runs 10 \
      --out "$work/tune-compile"
    tuned="$work/tune-compile/tiny-640x320-compile-tuned.toml"
    if [ -f "$tuned" ]; then
      step 300 $P "$tuned" --no-reference --batch-sizes 8 --out "$work/profile-compile-tuned"
    fi
    step 120 ncu --clock-control none --profile-from-start off --section SpeedOfLight --section MemoryWorkloadAnalysis \
      --csv --log-file "$work/ncu.csv" python3 benchmarks/ncu_ops.py
    step 10 python3 benchmarks/ncu_ops.py --summarise "$work/ncu.csv" --out "$work/ncu.md"
    step 150 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320-compile.toml --calls 3 --out "$work/bd-tiny-compile.txt"
    step 150 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320-compile.toml --batch 8 --calls 2 --out "$work/bd-tiny-compile-b8.txt"
    # A/B of the engine's cudnn_benchmark default (on since session 7): the eager profile with it off
    printf 'cudnn_benchmark = false\n' | cat - profiles/tiny-640x320.toml \
      | sed 's/^name = .*/name = "tiny-640x320-no-cudnn-benchmark"/' > "$work/tiny-640x320-no-cudnn-benchmark.toml"
    step 60 $P "$work/tiny-640x320-no-cudnn-benchmark.toml" --no-reference --out "$work/profile-tiny-no-cudnn-benchmark"
    step 60 compute-sanitizer --tool memcheck --error-exitcode 3 python3 benchmarks/sanitize_warp.py > "$work/memcheck.txt" 2>&1
    racecheck 60
    step 120 "${MATHDX_ENV[@]}" python3 benchmarks/bench_ops.py --runs 20 --quick --backends warp --out "$work/ops-mathdx"
    step 300 $P profiles/large-640x320-compile.toml --no-reference --out "$work/profile-large-compile"
    step 60 env TWINS_RT_WARP_RECORDED_LAUNCH=0 python3 benchmarks/bench_ops.py --runs 20 --quick --groups corr,attention \
      --backends warp --out "$work/ops-plain-launch"
    step 60 env TWINS_RT_PAIRWISE_FORWARD=simt python3 benchmarks/bench_ops.py --runs 20 --quick --groups pairwise \
      --backends warp --out "$work/ops-pairwise-simt"
    step 40 python3 benchmarks/profiler_breakdown.py profiles/tiny-640x320.toml --calls 3 --out "$work/bd-tiny-fp16.txt"
    step 70 $P --backbones tiny,small,base,large --precision fp16 --cuda-graph --no-reference --out "$work/backbones-fp16-graph"
    step 150 python3 -m twins_rt tune profiles/tiny-640x320.toml --passes 1 --runs 10 --out "$work/tune"
    # cold compile (empty inductor cache per process) of the whole forward against the regions
    # (regions first: the shorter one; each scope's row is written as it finishes)
    step 480 python3 benchmarks/compile_time.py profiles/tiny-640x320-compile.toml --scopes regions,model --runs 20 \
      --timeout 230 --out "$work/compile-time"
    [ -f "$work/memcheck.txt" ] && tail -5 "$work/memcheck.txt" ;;
  *) echo "gpu_fastpath.sh: PART must be 1, 2, 3, 4, s0, s1, s2 or session, got ${PART}" >&2; exit 2 ;;
esac
finish
