"""Where a training step's time goes: data, host->device, forward, loss (matcher inside), backward, optimiser.

Takes every ``twins-rt train`` flag (same defaults: Tiny, stereo + semantic, SyntheticScenes,
512x256 crops, bfloat16 autocast on CUDA) and runs ``--warmup`` steps, then ``--measure``
timed steps of the real :meth:`Trainer.train_step`. Each phase is bracketed by a device
synchronisation, so the phases add up to the step and a phase's time is its own, not the
queue's (the synchronisations cost a little: ``step_s`` without them is reported as
``free_running_step_s``, timed over the same number of steps after the phased ones).

- ``data`` is the loader's ``next()`` (with ``--workers 0`` the samples are generated and
  augmented in the main process; with workers, the wait that remains).
- ``matcher`` is the Hungarian matcher inside ``loss`` (every decoder layer's call, summed).
- ``pairs_per_s`` = batch / free-running step time: the number to hold against a target
  such as the training target of >= 30 pairs/s at 512x256 for Tiny on one H100.

``--torch-profile FILE`` writes torch.profiler's table (sorted by device time) of two
more steps.

    python benchmarks/train_profile.py --batch-size 2 --crop 512x256 --json train_profile.json
    python benchmarks/train_profile.py --backbone atto --crop 64x32 --measure 2 --warmup 1 --device cpu
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

from twins_rt.commands import train as train_cmd
from twins_rt.train.losses import HungarianMatcher

PHASES = ("data", "to_device", "teacher", "forward", "loss", "backward", "optimizer")


class PhaseTimer:
    """Wall time per phase, each bracketed by a device synchronisation (no-op on the CPU)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.totals: dict[str, float] = defaultdict(float)

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def phase(self, name: str):
        self.sync()
        t = time.perf_counter()
        try:
            yield
        finally:
            self.sync()
            self.totals[name] += time.perf_counter() - t


def _time_matcher(timer: PhaseTimer):
    """Patch HungarianMatcher.match_layers to add its time to ``timer.totals['matcher']``; returns the undo."""
    original = HungarianMatcher.match_layers

    def timed(self, *args, **kwargs):
        with timer.phase("matcher"):
            return original(self, *args, **kwargs)

    HungarianMatcher.match_layers = timed
    return lambda: setattr(HungarianMatcher, "match_layers", original)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    train_cmd.add_arguments(p)
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first (default: 3)")
    p.add_argument("--measure", type=int, default=10, help="timed steps (default: 10)")
    p.add_argument("--json", help="write the result here (default: print only)")
    p.add_argument("--torch-profile", help="write torch.profiler's table of two more steps here (default: none)")
    args = p.parse_args(argv)
    if args.warmup < 0 or args.measure < 1:
        p.error(f"--warmup >= 0 and --measure >= 1 expected, got {args.warmup} and {args.measure}")
    tmp = tempfile.TemporaryDirectory(prefix="twins-train-profile-")
    if args.out is None:
        args.out = tmp.name
    args.overwrite = True
    args.progress = False
    config = train_cmd.build_config(args)
    steps_needed = args.warmup + 2 * args.measure + (2 if args.torch_profile else 0)
    config.steps = max(config.steps, steps_needed)

    from twins_rt.train.loop import Trainer

    trainer = Trainer(config)
    dev = trainer.device
    loader = iter(trainer.loader())
    timer = PhaseTimer(dev)

    for _ in range(args.warmup):
        trainer.train_step(next(loader))
    timer.sync()

    undo = _time_matcher(timer)
    untimed, trainer.phase = trainer.phase, timer.phase
    t0 = time.perf_counter()
    try:
        for _ in range(args.measure):
            with timer.phase("data"):
                batch = next(loader)
            trainer.train_step(batch)
    finally:
        undo()
        trainer.phase = untimed
    phased_s = (time.perf_counter() - t0) / args.measure

    t1 = time.perf_counter()
    for _ in range(args.measure):
        trainer.train_step(next(loader))
    timer.sync()
    free_s = (time.perf_counter() - t1) / args.measure

    per_step = {k: timer.totals[k] / args.measure for k in (*PHASES, "matcher") if k in timer.totals}
    accounted = sum(v for k, v in per_step.items() if k != "matcher")
    batch = config.batch_size
    result = {
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "backbone": config.model.backbone, "geometry": config.model.geometry, "parsing": config.model.parsing,
        "batch_size": batch, "crop_hw": list(config.crop) if config.crop else None, "iters": config.model.iters,
        "amp": trainer.amp, "amp_dtype": str(trainer.amp_dtype).replace("torch.", "") if trainer.amp else None,
        "workers": trainer.num_workers, "warmup": args.warmup, "measure": args.measure,
        "phases_s": {k: round(v, 5) for k, v in per_step.items()},
        "unaccounted_s": round(phased_s - accounted, 5),
        "phased_step_s": round(phased_s, 5),
        "free_running_step_s": round(free_s, 5),
        "pairs_per_s": round(batch / free_s, 3),
        "peak_mb": round(torch.cuda.max_memory_allocated(dev) / 2**20, 1) if dev.type == "cuda" else None,
    }
    if args.torch_profile:
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        with profile(activities=acts) as prof:
            for _ in range(2):
                trainer.train_step(next(loader))
            timer.sync()
        key = "self_cuda_time_total" if dev.type == "cuda" else "self_cpu_time_total"
        Path(args.torch_profile).write_text(f"{result['device']}: two training steps, {config.model.backbone}, batch {batch}\n"
                                            + prof.key_averages().table(sort_by=key, row_limit=60) + "\n")
        result["torch_profile"] = args.torch_profile
    print(format_table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}")
    tmp.cleanup()
    return 0


def format_table(r: dict) -> str:
    step = r["phased_step_s"]
    lines = [f"{r['device']}: {r['backbone']} {r['geometry']}+{r['parsing']}, batch {r['batch_size']}, crop {r['crop_hw']}, "
             f"amp {r['amp_dtype']}, workers {r['workers']}",
             "| phase | ms / step | share |", "|---|---|---|"]
    for k, v in r["phases_s"].items():
        name = "  (matcher, inside loss)" if k == "matcher" else k
        lines.append(f"| {name} | {1e3 * v:.1f} | {100 * v / step:.0f} % |")
    lines.append(f"| (unaccounted) | {1e3 * r['unaccounted_s']:.1f} | {100 * r['unaccounted_s'] / step:.0f} % |")
    lines.append(f"phased step {1e3 * step:.1f} ms; free-running step {1e3 * r['free_running_step_s']:.1f} ms "
                 f"= {r['pairs_per_s']:.2f} pairs/s")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
