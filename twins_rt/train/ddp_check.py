"""Multi-process training checks (decision D-38): ranks in step, mask count all-reduced, rank-0 checkpoints, resume.

:func:`run_ddp_checks` is called on every process of a job (``torchrun``, or the
``torch.multiprocessing`` workers of ``tests/test_train_ddp.py``), with the same
:class:`~twins_rt.train.config.TrainConfig`. It trains three times in ``out_dir``:

1. ``full``: ``steps`` optimiser steps;
2. ``part``: the same run stopped after ``resume_at`` steps (its checkpoint);
3. ``part`` again with ``resume`` = that checkpoint, up to ``steps``;

and returns (the same dict on every rank)::

    world, backend, device, steps, resume_at, ddp (the model was DDP-wrapped)
    checksums        {"full": [sha256 of the parameters per rank], "resumed": [...], "teacher_full": [...]}
    in_step          every rank's parameters (and teacher) identical after "full" and after "resumed"
    resume_max_abs   max |full - resumed| over the parameters (0.0: the resumed run replays the full one)
    resume_ok        resume_max_abs <= resume_atol (see :func:`run_ddp_checks`)
    saves            checkpoint writes per rank (rank 0 only; 3 = full, part, resumed); saves_ok
    num_masks        per step: [local count per rank], the count the set loss used per rank
    num_masks_ok     every rank used max(mean of the local counts, 1) at every step (Mask2Former)
    pairs_per_s      image pairs per second of the "full" run, all ranks together, first step excluded
    ok               all of the above hold

Nothing here assumes a backend: the process group is the caller's, or one this function
creates (NCCL on CUDA, gloo on the CPU) and destroys; collectives go through
``all_gather_object``, which works with both (NCCL needs ``torch.cuda.set_device``, which the
Trainer does). ``benchmarks/ddp_check.sh`` runs it under ``torchrun`` with NCCL.
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from dataclasses import replace
from pathlib import Path

import torch
import torch.distributed as dist

from twins_rt.errors import ConfigError
from twins_rt.train.config import TrainConfig


def _gather(obj) -> list:
    if dist.is_available() and dist.is_initialized():
        out = [None] * dist.get_world_size()
        dist.all_gather_object(out, obj)
        return out
    return [obj]


def param_checksum(module: torch.nn.Module) -> str:
    """SHA-256 of every parameter and buffer (float32 bytes, state-dict order)."""
    h = hashlib.sha256()
    for name, t in module.state_dict().items():
        h.update(name.encode())
        t = t.detach().cpu().contiguous()
        h.update((t.float() if t.is_floating_point() else t).reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class _Recorder:
    """Counts checkpoint writes (patches ``twins_rt.train.loop.save_checkpoint``) and records per-step counts."""

    def __init__(self) -> None:
        self.saves = 0

    def __enter__(self) -> "_Recorder":
        from twins_rt.train import loop

        self._loop, self._orig = loop, loop.save_checkpoint

        def counting(path, state):
            self.saves += 1
            return self._orig(path, state)

        loop.save_checkpoint = counting
        return self

    def __exit__(self, *exc) -> None:
        self._loop.save_checkpoint = self._orig


def _train(config: TrainConfig, steps_log: list | None = None):
    from twins_rt.train.loop import Trainer, _unwrap

    trainer = Trainer(config)
    crit = getattr(getattr(trainer.objective, "loss", None), "criterion", None)
    step = trainer.train_step

    def recorded(batch):
        rec = step(batch)
        if steps_log is not None:
            steps_log.append((time.perf_counter(), getattr(crit, "num_masks_local", None), getattr(crit, "num_masks", None)))
        return rec

    trainer.train_step = recorded
    trainer.run()
    model = _unwrap(trainer.model)
    return trainer, model


def run_ddp_checks(base: TrainConfig, *, out_dir: str | Path, steps: int = 3, resume_at: int = 2,
                   resume_atol: float | None = None) -> dict:
    """Run the three trainings of the module docstring on this process and return the checks.

    ``resume_atol``: the largest ``resume_max_abs`` that passes. On the CPU the resumed run
    replays the full one bit for bit (0.0); CUDA kernels with atomics (``grid_sample``'s
    backward) are not deterministic, and one AdamW step moves a parameter by up to about
    ``lr`` whatever the gradient's size, so the default is ``3 * lr * (steps - resume_at)``.
    """
    if not (1 <= resume_at < steps):
        raise ConfigError(f"resume_at: expected 1 <= resume_at < steps = {steps}, got {resume_at}")
    out = Path(out_dir)
    created = False
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        use_cuda = torch.cuda.is_available() and (base.device is None or base.device.startswith("cuda"))
        if use_cuda:
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        created = True
    world = dist.get_world_size() if dist.is_initialized() else 1
    try:
        common = dict(progress=False, overwrite=True, keep_every=None)
        log: list = []
        with _Recorder() as rec:
            trainer, model = _train(replace(base, steps=steps, out_dir=str(out / "full"),
                                            checkpoint_interval=steps + 1, **common), log)
            full = {k: v.detach().float().cpu().clone() for k, v in model.state_dict().items() if v.is_floating_point()}
            sums = {"full": _gather(param_checksum(model))}
            if trainer.teacher is not None:
                sums["teacher_full"] = _gather(param_checksum(trainer.teacher.module))
            _train(replace(base, steps=resume_at, out_dir=str(out / "part"), checkpoint_interval=resume_at, **common))
            ckpt = out / "part" / "checkpoint_last.pt"
            trainer2, model2 = _train(replace(base, steps=steps, out_dir=str(out / "part"), resume=str(ckpt),
                                              checkpoint_interval=steps + 1, progress=False, keep_every=None))
            sums["resumed"] = _gather(param_checksum(model2))
            if trainer2.teacher is not None:
                sums["teacher_resumed"] = _gather(param_checksum(trainer2.teacher.module))
        diff = max(float((v.detach().float().cpu() - full[k]).abs().max()) for k, v in model2.state_dict().items()
                   if k in full)
        saves = _gather(rec.saves)
        counts = _gather([(loc, used) for _, loc, used in log])
        per_step = []
        masks_ok = all(c[0][0] is not None for c in counts)
        for i in range(steps):
            local = [c[i][0] for c in counts]
            used = [c[i][1] for c in counts]
            per_step.append({"local": local, "used": used})
            if masks_ok:
                want = max(sum(local) / len(local), 1.0)
                masks_ok = masks_ok and all(math.isclose(u, want, rel_tol=1e-6) for u in used)
        times = [t for t, _, _ in log]
        pairs = world * base.batch_size * (len(times) - 1)
        local_rate = pairs / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else None
        rates = [r for r in _gather(local_rate) if r is not None]
        pairs_per_s = min(rates) if rates else None  # the ranks wait for each other: the slowest one's view
        in_step = all(len(set(v)) == 1 for v in sums.values())
        result = {
            "world": world, "backend": dist.get_backend() if dist.is_initialized() else None,
            "device": str(trainer.device), "steps": steps, "resume_at": resume_at,
            "ddp": isinstance(trainer.model, torch.nn.parallel.DistributedDataParallel),
            "checksums": sums, "in_step": in_step, "resume_max_abs": diff,
            "saves": saves, "num_masks": per_step, "num_masks_ok": masks_ok,
            "pairs_per_s": pairs_per_s,
        }
        atol = 3.0 * base.lr * (steps - resume_at) if resume_atol is None else resume_atol
        result["resume_ok"] = diff <= atol
        result["saves_ok"] = saves[0] == 3 and all(s == 0 for s in saves[1:])
        result["ok"] = bool(in_step and masks_ok and result["saves_ok"] and result["resume_ok"])
        return result
    finally:
        if created:
            dist.destroy_process_group()


__all__ = ["run_ddp_checks", "param_checksum"]
