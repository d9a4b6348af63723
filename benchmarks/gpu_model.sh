#!/usr/bin/env bash
# The model's GPU run (issues 3 and 5), after `.device/b/gpu-setup.sh install` and
# `source /tmp/twins-env.sh`:  bash benchmarks/gpu_model.sh "$OUT"
# Everything lands in one archive, $OUT/model-results.tar.gz (the device returns at most 8 files):
#   params.md, backbones-fp32.*, backbones-fp16.* (twins-rt profile --backbones),
#   profiles.* (the shipped 640x320 / KITTI / Cityscapes profiles, their fp32 eager references,
#   batch 4 and 8, an input-size sweep), tune-*.{json,md} + the tuned profile,
#   torch-profiler.txt (where the time of the slowest profile goes).
set -uo pipefail
out=${1:?usage: gpu_model.sh OUT_DIR}
work=$(mktemp -d)
status=0
step() { echo "== $*"; "$@" || { echo "FAILED: $*"; status=1; }; }
step python3 -m twins_rt params > "$work/params.md"
cat "$work/params.md"
for prec in fp32 fp16; do
  step python3 -m twins_rt profile --backbones tiny,small,base,large --size 640x320 --precision "$prec" \
    --out "$work/backbones-$prec" ${PROFILE_ARGS:-}
done
step python3 -m twins_rt profile profiles/tiny-640x320.toml profiles/small-640x320.toml \
  profiles/base-640x320.toml profiles/large-640x320.toml profiles/kitti-1248x384.toml \
  profiles/cityscapes-2048x1024-instance-flow.toml --batches 4,8 --sizes 320x160,960x480,1280x640 \
  --out "$work/profiles" ${PROFILE_ARGS:-}
step python3 -m twins_rt tune profiles/tiny-640x320.toml --out "$work/tune" --runs 20 --passes 1 ${TUNE_ARGS:-}
step python3 benchmarks/profiler_breakdown.py profiles/large-640x320.toml --out "$work/torch-profiler.txt"
tar -C "$work" -czf "$out/model-results.tar.gz" .
ls -la "$work" "$out"
exit $status
