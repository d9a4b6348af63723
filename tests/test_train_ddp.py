"""Two CPU processes (gloo) train the same tiny model through DDP (decision D-38, the CPU part).

:func:`twins_rt.train.ddp_check.run_ddp_checks` on each process, semi-supervised (teacher,
pseudo labels, set loss): the ranks stay in step (identical parameter and teacher checksums
after N steps), the set loss's mask count is all-reduced (every rank divides by the mean of
the ranks' counts, as Mask2Former), checkpoints are written once, by rank 0, and a run resumed
with 2 processes from its step-2 checkpoint ends where the uninterrupted run ends.
``benchmarks/ddp_check.sh`` runs the same function under torchrun + NCCL on two GPUs.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, out_dir: str, init: str) -> None:
    import os

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    from test_train import tiny_config

    from twins_rt.train.ddp_check import run_ddp_checks

    # two images per process with 1-2 objects each: the local mask counts differ between the ranks
    base = tiny_config(Path(out_dir), "unused", mode="semi", device="cpu", init=init, batch_size=2)
    result = run_ddp_checks(base, out_dir=Path(out_dir) / "runs", steps=3, resume_at=2)
    # and the plain path, as `torchrun ... -m twins_rt train` takes it: one DDP step
    from dataclasses import replace

    from twins_rt.train.loop import Trainer

    trainer = Trainer(replace(base, steps=1, out_dir=str(Path(out_dir) / "direct")))
    assert isinstance(trainer.model, torch.nn.parallel.DistributedDataParallel)
    result["direct_steps"] = trainer.run().steps
    with open(f"{out_dir}/rank{rank}.json", "w") as f:
        json.dump(result, f)
    dist.destroy_process_group()


def test_ddp_two_gloo_processes(tmp_path):
    from test_train import tiny_init

    from twins_rt.train import load_checkpoint
    from twins_rt.train.logs import read_jsonl

    init = tiny_init(tmp_path)
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path), init), nprocs=2, join=True)
    r0 = json.loads((tmp_path / "rank0.json").read_text())
    r1 = json.loads((tmp_path / "rank1.json").read_text())
    assert r0["ddp"] and r0["world"] == 2 and r0["backend"] == "gloo"
    # in step: identical checksums on both ranks, after the full run and after the resumed one
    for key in ("full", "teacher_full", "resumed", "teacher_resumed"):
        assert len(r0["checksums"][key]) == 2 and r0["checksums"][key][0] == r0["checksums"][key][1], key
    assert r0["in_step"] and r0 == r1  # every rank returns the same gathered result
    # the set loss's mask count: all-reduced, the mean of the ranks' local counts (>= 1)
    assert r0["num_masks_ok"]
    steps = r0["num_masks"]
    assert len(steps) == 3 and all(len(s["local"]) == 2 and s["used"][0] == s["used"][1] for s in steps)
    assert any(s["local"][0] != s["local"][1] for s in steps), "pick data where the ranks' counts differ"
    assert all(s["used"][0] == max(sum(s["local"]) / 2, 1.0) for s in steps)
    # checkpoints: rank 0 writes (full, part, resumed), rank 1 never
    assert r0["saves"] == [3, 0] and r0["saves_ok"]
    runs = tmp_path / "runs"
    ckpt = load_checkpoint(runs / "full" / "checkpoint_last.pt")
    assert ckpt["step"] == 3 and len(ckpt["rng"]) == 2 and ckpt["teacher"] is not None
    assert sorted(p.name for p in (runs / "full").iterdir() if p.suffix in (".pt", ".tmp")) == ["checkpoint_last.pt"]
    # resume with 2 processes: the part run resumed from step 2 ends where the full run ends
    assert r0["resume_max_abs"] == 0.0 and r0["checksums"]["resumed"] == r0["checksums"]["full"]
    assert r0["checksums"]["teacher_resumed"] == r0["checksums"]["teacher_full"]
    assert [r["step"] for r in read_jsonl(runs / "part" / "log.jsonl")] == [1, 2, 3]
    assert load_checkpoint(runs / "part" / "checkpoint_last.pt")["step"] == 3
    assert r0["ok"] and r0["direct_steps"] == 1 and (tmp_path / "direct" / "checkpoint_last.pt").exists()
