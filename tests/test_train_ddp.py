"""Two CPU processes (gloo) train the same tiny model through DDP and stay in sync."""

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


def _worker(rank: int, world: int, port: int, out_dir: str, mode: str) -> None:
    import os

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    from test_train import tiny_config

    from twins_rt.train import Trainer

    trainer = Trainer(tiny_config(Path(out_dir), "ddp", mode=mode, steps=2, device="cpu"))
    assert isinstance(trainer.model, torch.nn.parallel.DistributedDataParallel)
    result = trainer.run()
    params = torch.cat([p.detach().flatten() for p in trainer.model.module.parameters()])
    gathered = [torch.zeros_like(params) for _ in range(world)]
    dist.all_gather(gathered, params)
    in_sync = all(torch.equal(gathered[0], g) for g in gathered)
    with open(f"{out_dir}/rank{rank}.json", "w") as f:
        json.dump({"in_sync": in_sync, "steps": result.steps, "checkpoint": str(result.checkpoint)}, f)
    dist.destroy_process_group()


def test_ddp_two_gloo_processes(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path), "semi"), nprocs=2, join=True)
    r0 = json.loads((tmp_path / "rank0.json").read_text())
    r1 = json.loads((tmp_path / "rank1.json").read_text())
    assert r0["in_sync"] and r1["in_sync"] and r0["steps"] == r1["steps"] == 2
    assert (tmp_path / "ddp" / "checkpoint_last.pt").exists() and r1["checkpoint"] == "None"
    from twins_rt.train import load_checkpoint

    ckpt = load_checkpoint(tmp_path / "ddp" / "checkpoint_last.pt")
    assert ckpt["step"] == 2 and len(ckpt["rng"]) == 2 and ckpt["teacher"] is not None
    assert len((tmp_path / "ddp" / "log.jsonl").read_text().splitlines()) == 2
