#!/usr/bin/env bash
# The multi-process checks (decision D-38) on a 2-GPU machine: twins_rt.train.ddp_check.run_ddp_checks (the checks of
# tests/test_train_ddp.py, there on the CPU with gloo) under torchrun + NCCL, TwInS-Tiny on
# SyntheticScenes at the paper's 256x512 crop, batch 1 per GPU (the paper: 2 GPUs x 1).
#   1 GPU  (torchrun --nproc-per-node 1): pairs/s, checksums
#   2 GPUs (torchrun --nproc-per-node 2, NCCL): ranks in step (checksums after N steps),
#          set-loss mask count all-reduced, checkpoints written once by rank 0, resume with
#          2 processes; pairs/s
#   2 GPUs, semi mode (--init = the 2-GPU run's checkpoint): the same checks with the teacher
# Writes $OUT/ddp_check.json (both runs' results, the speed-up, the cards) and the logs.
# NOT RUN YET: written while no multi-GPU machine kind was lent (2026-12-16). Usage:
#   OUT=benchmarks/results/<machine>-ddp bash benchmarks/ddp_check.sh
# Settings (env): STEPS (30), RESUME_AT (20), SEMI_STEPS (6), CROP_H / CROP_W (256 / 512),
# BACKBONE (tiny), AMP (1), DEVICE (cuda; cpu only to smoke-test the script, with gloo),
# NUM_POINTS (the set loss's points, default 12544). NVLink multicast stays off (NCCL_NVLS_ENABLE=0, the device README).
set -uo pipefail
OUT=${OUT:-benchmarks/results/ddp-check-$(hostname)}
STEPS=${STEPS:-30}; RESUME_AT=${RESUME_AT:-20}; SEMI_STEPS=${SEMI_STEPS:-6}
CROP_H=${CROP_H:-256}; CROP_W=${CROP_W:-512}; BACKBONE=${BACKBONE:-tiny}; AMP=${AMP:-1}
export NCCL_NVLS_ENABLE=0 OMP_NUM_THREADS=${OMP_NUM_THREADS:-4}
mkdir -p "$OUT"
nvidia-smi --query-gpu=index,name,driver_version,memory.total --format=csv > "$OUT/device.txt" 2>&1
nvidia-smi topo -m > "$OUT/topo.txt" 2>&1
driver=$OUT/ddp_driver.py
cat > "$driver" <<'PY'
import json, os, sys
from pathlib import Path

import torch

from twins_rt.data import DataConfig
from twins_rt.train import ModelConfig, TrainConfig
from twins_rt.train.ddp_check import run_ddp_checks

out, mode, steps, resume_at = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
init = sys.argv[5] if len(sys.argv) > 5 else None
env = os.environ
base = TrainConfig(
    model=ModelConfig(backbone=env.get("BACKBONE", "tiny")), data=DataConfig(name="synthetic"),
    mode=mode, init=init, batch_size=1, crop=(int(env.get("CROP_H", 256)), int(env.get("CROP_W", 512))),
    amp=env.get("AMP", "1") == "1", device=env.get("DEVICE", "cuda"), log_interval=5, out_dir=str(out / "unused"),
    loss_options={"num_points": int(env["NUM_POINTS"])} if env.get("NUM_POINTS") else {},
)
result = run_ddp_checks(base, out_dir=out, steps=steps, resume_at=resume_at)
result["cards"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
if int(env.get("RANK", "0")) == 0:
    (out / "result.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: result[k] for k in ("world", "backend", "ok", "in_step", "num_masks_ok", "saves",
                                            "resume_max_abs", "pairs_per_s")}))
PY
run() {  # run NAME NPROC MODE STEPS RESUME_AT [INIT]
  local name=$1 n=$2; shift 2
  echo "== [$(date +%T)] $name: torchrun --nproc-per-node $n $*"
  timeout 1200 torchrun --standalone --nproc-per-node "$n" "$driver" "$OUT/$name" "$@" > "$OUT/$name.log" 2>&1
  echo "== rc=$? [$(date +%T)]"; tail -n 1 "$OUT/$name.log"
}
run gpu1 1 supervised "$STEPS" "$RESUME_AT"
run gpu2 2 supervised "$STEPS" "$RESUME_AT"
run gpu2-semi 2 semi "$SEMI_STEPS" $((SEMI_STEPS - 2)) "$OUT/gpu2/full/checkpoint_last.pt"
python3 - "$OUT" <<'PY'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
runs = {n: json.loads((out / n / "result.json").read_text()) if (out / n / "result.json").exists() else None
        for n in ("gpu1", "gpu2", "gpu2-semi")}
rate = {n: (r or {}).get("pairs_per_s") for n, r in runs.items()}
summary = {
    "device": (out / "device.txt").read_text(),
    "pairs_per_s": {"1_gpu": rate["gpu1"], "2_gpus": rate["gpu2"]},
    "speedup": rate["gpu2"] / rate["gpu1"] if rate["gpu1"] and rate["gpu2"] else None,
    "checksums": {n: (r or {}).get("checksums") for n, r in runs.items()},
    "ok": {n: (r or {}).get("ok") for n, r in runs.items()},
    "runs": runs,
}
(out / "ddp_check.json").write_text(json.dumps(summary, indent=1))
print(json.dumps({k: summary[k] for k in ("pairs_per_s", "speedup", "ok")}))
PY
rm -rf "$OUT"/gpu1/{full,part} "$OUT"/gpu2/{full,part,unused} "$OUT"/gpu2-semi/{full,part,unused} "$OUT"/gpu1/unused  # checkpoints: large
