"""The training loop: supervised pre-training and semi-supervised training with an EMA teacher.

One :class:`Trainer` holds the model (DDP-wrapped when ``WORLD_SIZE > 1``), AdamW, the LR
schedule, the AMP GradScaler, the EMA teacher (semi mode) and the step counter.

Data order (decision): batches are a pure function of ``(seed, step, rank)``. The global
sample position ``p = (step * world + rank) * batch + j`` picks ``perm_e[p mod N]`` with
``perm_e`` a permutation seeded by ``(seed, e = p // N)`` (epochs without replacement, ranks
disjoint), and the augmentation of that sample draws from a generator seeded by
``(seed, p)``. Resuming at step s therefore replays exactly the batches an uninterrupted
run would see, with any number of loader workers and no sampler state in the checkpoint.

Semi-supervised step (paper Sect. III-D): the teacher (EMA of the student, eval mode,
no grad) predicts on the weak view; its last iteration is the pseudo label wherever its
uncertainty is below the per-image tau (:func:`pseudo_label_mask`); the student is trained
on the strong view (same crop) with the geometry losses against the pseudo labels
(geometry ground truth in the data is NOT used in this mode) and the parsing loss against
the parsing labels, wherever the data has them. The teacher is updated after every
optimiser step, with the momentum of ``TrainConfig.ema_schedule`` at that step (logged as
``ema_momentum``).

Semi-supervised start (decision D-30): ``mode = "semi"`` without ``init`` or ``resume`` is refused
(:meth:`TrainConfig.check_semi_start`, naming ``--init``). ``init`` from a checkpoint that holds
an EMA teacher loads the teacher unless ``init_from = "student"``; the teacher and the student
then both start as those weights. The student's uncertainty head is frozen
(``requires_grad=False``, so neither the optimiser nor DDP sees it) and the NLL / KL terms are
not computed, unless ``semi_uncertainty = True``: the reasons are in :mod:`twins_rt.train.config`.

A step whose loss or gradient norm is not finite is skipped (no optimiser or EMA update, logged);
the decision is the same on every rank because DDP all-reduces the gradients first. Non-finite
predictions reach the loss (the Hungarian matcher matches on a finite stand-in), give a
non-finite gradient and are skipped the same way. Each log record counts the interval's
skipped steps (``skipped``, ``skipped_steps``); its means are over the finite values. It also
holds ``step``, ``time`` (seconds since this process's loop began), ``start_step`` (the step
this process started from: a resumed run's log has one value per process) and ``pairs_per_s``
(training pairs over the interval, every process together; the first interval of a process
includes its start-up and, with ``compile``, the compile).

Seeds: ``torch``, ``numpy`` and Python's ``random`` are seeded with ``config.seed``.

One run per folder: the Trainer holds ``out_dir``'s run lock (:class:`twins_rt._runlock.RunLock`,
rank 0 only) from its construction to the end of :meth:`Trainer.run`; a second run into the
same folder is refused naming the holder's pid. Folders the Trainer created are removed again
when its construction fails (a resume with nothing left to do leaves no new folder).

Interruption (decision): the first SIGINT (Ctrl-C) or SIGTERM asks the loop to stop after the
step in progress; the run then writes its log record and its checkpoint as at the end of a
run, prints one line saying where the checkpoint is and how to resume, and
:attr:`TrainResult.interrupted` names the signal. A second signal stops at once (the last
checkpoint written stays intact: checkpoints are written atomically). Under DDP every process
follows rank 0's decision, checked at log intervals like ``max_minutes``. Data-loader workers
ignore SIGINT, so Ctrl-C in a terminal does not kill them under the main process.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import math
import os
import random
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from twins_rt._files import make_dirs, remove_empty_dirs
from twins_rt._runlock import RunLock, holder
from twins_rt._state import check_state_fits, load_state_checked, read_safetensors_with_meta
from twins_rt.data.augment import WeakStrongViews, collate, train_transform
from twins_rt.data.registry import build_dataset
from twins_rt.errors import CheckpointError, ConfigError, OutputExistsError
from twins_rt.train.checkpoint import load_checkpoint, model_state, rng_state, save_checkpoint, set_rng_state
from twins_rt.train.config import ModelConfig, TrainConfig
from twins_rt.train.ema import EMATeacher, ema_momentum
from twins_rt.train.logs import JsonlLog, plot_loss_curve
from twins_rt.train.objective import Objective
from twins_rt.train.pseudo import pseudo_label_mask

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- data order
class StepBatches(torch.utils.data.Dataset):
    """``batches[step]`` = the (collated) batch of ``step`` for this rank; see the module docstring."""

    def __init__(self, dataset, *, batch_size: int, seed: int, rank: int, world: int, crop, mode: str) -> None:
        self.dataset = dataset
        self.batch_size = batch_size
        self.seed = seed
        self.rank = rank
        self.world = world
        self.semi = mode == "semi"
        self.transform = WeakStrongViews(crop_size=crop) if self.semi else train_transform(crop)
        self._perm_epoch, self._perm = -1, None

    def __len__(self) -> int:
        return 2**62

    def _index(self, p: int) -> int:
        n = len(self.dataset)
        e = p // n
        if e != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, e]).permutation(n)
            self._perm_epoch = e
        return int(self._perm[p % n])

    def __getitem__(self, step: int):
        samples = []
        for j in range(self.batch_size):
            p = (step * self.world + self.rank) * self.batch_size + j
            g = torch.Generator().manual_seed(int(np.random.SeedSequence([self.seed, p, 1]).generate_state(1, np.uint64)[0] >> 1))
            samples.append(self.transform(self.dataset[self._index(p)], g))
        if self.semi:
            return collate([w for w, _ in samples]), collate([s for _, s in samples])
        return collate(samples)


def _to(batch: dict, device: torch.device) -> dict:
    out = {}
    for k, v in batch.items():
        if torch.is_tensor(v):
            out[k] = v.to(device, non_blocking=True)
        elif k == "instances":
            out[k] = [{kk: vv.to(device) for kk, vv in inst.items()} for inst in v]
        else:
            out[k] = v
    return out


# ----------------------------------------------------------------------------- distributed
@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    created: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str | None) -> DistInfo:
    """Join the torchrun process group when ``WORLD_SIZE > 1`` (NCCL on CUDA, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    created = False
    if not dist.is_initialized():
        use_cuda = torch.cuda.is_available() and (device is None or device.startswith("cuda"))
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        created = True
    return DistInfo(rank=rank, world=world, local_rank=local, created=created)


# ----------------------------------------------------------------------------- trainer
@dataclass
class TrainResult:
    steps: int
    last: dict
    checkpoint: Path | None
    log: Path | None
    curve: Path | None
    interrupted: str | None = None  # the signal that stopped the run early ("SIGINT", "SIGTERM"), else None


def cached_imagenet_weights(backbone: str) -> Path | None:
    """The file of timm's default ImageNet weights for ``backbone`` if the Hugging Face cache
    holds it, else ``None``. Looks in the cache only: never touches the network."""
    import timm
    from huggingface_hub import try_to_load_from_cache

    from twins_rt.models.config import ALL_BACKBONES

    if backbone not in ALL_BACKBONES:
        return None
    cfg = timm.models.get_pretrained_cfg(ALL_BACKBONES[backbone][0])
    hub_id = getattr(cfg, "hf_hub_id", None) if cfg is not None else None
    if not hub_id:
        return None
    for filename in ("model.safetensors", "pytorch_model.bin"):
        found = try_to_load_from_cache(hub_id, filename)
        if isinstance(found, str):
            return Path(found)
    return None


def imagenet_init(mc: ModelConfig) -> ModelConfig:
    """The paper's recipe starts from ImageNet weights: use timm's, when the Hugging Face
    cache holds them, for a model config that names no ``pretrained`` option; else say once
    that training starts from random init. Returns the config to build (``options`` gets the
    cached file as ``pretrained``). Decision: the cache only, no download attempt, so training
    never waits on a network that is not there; pass ``--model-opt pretrained=true`` to
    download through timm where the hub is reachable."""
    if "pretrained" in mc.options:
        return mc
    path = cached_imagenet_weights(mc.backbone)
    if path is None:
        log.warning("train: no ImageNet weights for backbone %r in the Hugging Face cache; the ConvNeXt starts "
                    "from random init (the paper starts from ImageNet: --model-opt pretrained=true downloads "
                    "them where the hub is reachable)", mc.backbone)
        return mc
    log.info("train: ConvNeXt initialised from ImageNet weights %s", path)
    return dataclasses.replace(mc, options={**mc.options, "pretrained": str(path)})


def build_model(mc: ModelConfig, dataset=None) -> nn.Module:
    """:func:`twins_rt.create_model` from a :class:`ModelConfig`; ``num_classes=None`` and, for
    instance parsing, ``thing_classes`` come from the dataset."""
    import twins_rt

    num_classes = mc.num_classes if mc.num_classes is not None else getattr(dataset, "num_classes", None)
    if num_classes is None:
        raise ValueError("ModelConfig.num_classes: expected an int (the dataset does not say), got None")
    opts = dict(mc.options)
    if mc.parsing == "instance" and "thing_classes" not in opts and hasattr(dataset, "thing_classes"):
        opts["thing_classes"] = tuple(dataset.thing_classes)
    return twins_rt.create_model(mc.backbone, geometry=mc.geometry, parsing=mc.parsing, num_classes=num_classes,
                                 backend=mc.backend, **opts)


def resolve_workers(num_workers: int | None, device: torch.device) -> int:
    """``TrainConfig.num_workers``, with None (auto) as 0 on the CPU and ``min(8, cores - 1)`` on CUDA."""
    if num_workers is not None:
        return num_workers
    if device.type != "cuda":
        return 0
    return max(0, min(8, (os.cpu_count() or 1) - 1))


def _identity(batch):
    return batch


def _unwrap(m: nn.Module) -> nn.Module:
    return m.module if isinstance(m, nn.parallel.DistributedDataParallel) else m


class Trainer:
    """Build the model, optimiser, schedule, scaler and teacher of ``config``; resume when asked.

    Args:
        config: the run's settings.
        model: an already built model following ``spec/model.md`` (tests pass tiny ones);
            default :func:`twins_rt.create_model` from ``config.model``.
        objective: the loss (``Objective`` from :mod:`twins_rt.train.objective` by default).
    """

    def __init__(self, config: TrainConfig, *, model: nn.Module | None = None, objective: Objective | None = None) -> None:
        self.config = config
        config.check_semi_start()
        self._stop: str | None = None  # the signal that asked the loop to stop
        self._created, self._lock = check_out_dir(config)
        try:
            self._build(config, model=model, objective=objective)
        except BaseException:
            self.close()
            remove_empty_dirs(self._created)
            raise

    def close(self) -> None:
        """Release the run folder's lock (idempotent; :meth:`run` calls it when it ends)."""
        if self._lock is not None:
            self._lock.release()

    def _build(self, config: TrainConfig, *, model: nn.Module | None, objective: Objective | None) -> None:
        if config.device is not None and config.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"TrainConfig.device: {config.device!r} asks for CUDA, but torch sees no CUDA device "
                              "here; use --device cpu")
        self.dist = setup_distributed(config.device)
        if config.device is not None:
            dev = torch.device(config.device)
        else:
            dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if dev.type == "cuda" and self.dist.world > 1:
            dev = torch.device("cuda", self.dist.local_rank)
            torch.cuda.set_device(dev)
        self.device = dev
        torch.manual_seed(config.seed)
        np.random.seed(config.seed)
        random.seed(config.seed)
        self.dataset = build_dataset(config.data)
        if len(self.dataset) == 0:
            raise ValueError(f"TrainConfig.data: the dataset {config.data.name!r} ({config.data.split}) is empty")
        if model is None:
            # ImageNet weights when available, unless --init / --resume bring weights of their own
            fresh = config.init is None and config.resume is None
            model = build_model(imagenet_init(config.model) if fresh else config.model, self.dataset)
        model = model.to(dev)
        self.init_weights = None
        if config.init is not None:
            self.init_weights = load_init(model, config.init, init_from=config.init_from)
        if config.mode == "semi" and not config.semi_uncertainty:
            head = getattr(model, "uncertainty", None)
            if isinstance(head, nn.Module):
                for p in head.parameters():
                    p.requires_grad_(False)
        self.model = model
        mcfg = getattr(model, "config", None)
        self.objective = objective if objective is not None else Objective(
            num_classes=getattr(mcfg, "num_classes", config.model.num_classes), parsing=getattr(mcfg, "parsing", config.model.parsing),
            geometry_weight=config.geometry_weight, uncertainty_weight=config.uncertainty_weight,
            parsing_weight=config.parsing_weight, loss_options=config.loss_options,
        )
        self.teacher = EMATeacher(model, decay=config.ema_decay) if config.mode == "semi" else None
        # fused AdamW on CUDA (decision): one kernel for the whole update instead of foreach's
        # dozens of launches per step (AdamW was 10.8 ms of GPU time a Tiny step on the H100,
        # benchmarks/results/h100-2026-12-16-session2); same update rule, CPU keeps foreach
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, eps=config.eps, weight_decay=config.weight_decay,
                                           fused=True if dev.type == "cuda" else None)
        steps = max(config.steps, 1)
        if config.schedule == "onecycle":
            warm = max(1, int(0.01 * steps))
            fn = lambda s: (s + 1) / warm if s < warm else max(0.0, (steps - s) / max(steps - warm, 1))  # noqa: E731
        else:
            fn = lambda s: 1.0  # noqa: E731
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, fn)
        self.amp = config.amp and dev.type == "cuda"
        if dev.type == "cuda" and config.cudnn_benchmark:
            torch.backends.cudnn.benchmark = True  # fixed crops: see TrainConfig
        self.amp_dtype = torch.bfloat16 if config.amp_dtype == "bfloat16" else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp and self.amp_dtype == torch.float16)
        self.step = 0
        if config.resume is not None:
            self.load(config.resume)
            if self.step >= config.steps:
                raise ConfigError(f"TrainConfig.steps: --resume {config.resume} is at step {self.step} and steps = "
                                  f"{config.steps}: nothing left to train; pass --steps with a larger number")
        if self.dist.world > 1:
            ids = [dev.index] if dev.type == "cuda" else None
            self.model = nn.parallel.DistributedDataParallel(model, device_ids=ids, find_unused_parameters=config.find_unused_parameters)
        self.out_dir = Path(config.out_dir)
        # the compiled call shares the module's parameters; state_dict / save use self.model
        self.model_call = torch.compile(self.model, dynamic=False) if config.compile else self.model  # fixed crops
        self.phase = contextlib.nullcontext  # phase(name): a no-op context by default, see train_step
        self.num_workers = resolve_workers(config.num_workers, dev)

    # -- state ------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        rng = rng_state()
        if self.dist.world > 1:
            all_rng = [None] * self.dist.world
            dist.all_gather_object(all_rng, rng)
        else:
            all_rng = [rng]
        return {
            "model": _unwrap(self.model).state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "teacher": self.teacher.state_dict() if self.teacher is not None else None,
            "step": self.step,
            "rng": all_rng,
            "config": self.config.to_dict(),
        }

    def load(self, path: str | Path) -> None:
        """Resume: model, optimiser, scheduler, scaler, teacher, step and this rank's RNG states."""
        state = load_checkpoint(path, map_location=self.device, require_training=True)
        load_state_checked(_unwrap(self.model), state["model"], f"--resume {path}")
        if self.teacher is not None and state.get("teacher") is not None:
            check_state_fits(self.teacher.module, state["teacher"], f"--resume {path} (teacher)")
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self._apply_config_hyperparameters(path)
        if state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        if self.teacher is not None:
            if state.get("teacher") is not None:
                self.teacher.load_state_dict(state["teacher"])
            else:  # resuming a supervised checkpoint in semi mode: the teacher starts as the student
                self.teacher.load_state_dict(state["model"])
        self.step = int(state["step"])
        rngs = state["rng"]
        if len(rngs) == self.dist.world:
            set_rng_state(rngs[self.dist.rank])
        else:
            log.warning("resume: checkpoint has RNG states of %d process(es), this run has %d; reseeding", len(rngs), self.dist.world)
            torch.manual_seed(self.config.seed + 1000 * self.step + self.dist.rank)

    def _apply_config_hyperparameters(self, path) -> None:
        """After a resume the config's lr / weight_decay / eps win over the checkpoint's (see
        :mod:`twins_rt.train.config`); the schedule position (``last_epoch``) is kept."""
        cfg = self.config
        old = [(g.get("initial_lr", g["lr"]), g["weight_decay"], g["eps"]) for g in self.optimizer.param_groups]
        for g in self.optimizer.param_groups:
            g["initial_lr"], g["weight_decay"], g["eps"] = cfg.lr, cfg.weight_decay, cfg.eps
        sched = self.scheduler
        sched.base_lrs = [cfg.lr for _ in self.optimizer.param_groups]
        for g, lmbda in zip(self.optimizer.param_groups, sched.lr_lambdas):
            g["lr"] = cfg.lr * lmbda(sched.last_epoch)  # the formula LambdaLR itself applies
        sched._last_lr = [g["lr"] for g in self.optimizer.param_groups]
        new = (cfg.lr, cfg.weight_decay, cfg.eps)
        if any(o != new for o in old):
            log.info("resume %s: lr / weight_decay / eps %s from the config (the checkpoint had %s)", path, new, old[0])

    def save(self, path: str | Path) -> Path | None:
        state = self.state_dict()  # collective under DDP: every rank calls it
        out = save_checkpoint(path, state) if self.dist.main else None
        if self.dist.world > 1:
            dist.barrier()
        return out

    # -- one step -----------------------------------------------------------------------------------
    def _autocast(self):
        return torch.autocast(device_type=self.device.type, dtype=self.amp_dtype, enabled=self.amp)

    def train_step(self, batch) -> dict:
        """One optimiser step on ``batch`` (a collated dict, or ``(weak, strong)`` in semi mode).

        Its phases run inside ``self.phase(name)`` (``to_device``, ``teacher``, ``forward``,
        ``loss``, ``backward``, ``optimizer``): a no-op by default; ``benchmarks/train_profile.py``
        sets a timing one.
        """
        cfg = self.config
        phase = self.phase
        self.model.train()
        extra: dict = {}
        if cfg.mode == "semi":
            with phase("to_device"):
                weak, strong = (_to(b, self.device) for b in batch)
            with phase("teacher"), torch.no_grad(), self._autocast():
                tout = self.teacher.module(weak["target"], weak["source"], iters=cfg.model.iters)
                pseudo = tout["geometry"][-1].float().detach()
                mask = pseudo_label_mask(tout["uncertainty"].float(), cfg.alpha)
            extra["pseudo_share"] = float(mask.float().mean())
            data, geo_target, geo_valid = strong, pseudo, mask
        else:
            with phase("to_device"):
                data = _to(batch, self.device)
            key = "disparity" if "disparity" in data else "flow"
            geo_target, geo_valid = data[key], data["valid"]
        with phase("forward"), self._autocast():
            out = self.model_call(data["target"], data["source"], iters=cfg.model.iters)
        with phase("loss"):
            losses = self.objective(out, data, geometry_target=geo_target, geometry_valid=geo_valid,
                                    uncertainty=cfg.mode != "semi" or cfg.semi_uncertainty)
        with phase("backward"):
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(losses["loss"]).backward()
        with phase("optimizer"):
            self.scaler.unscale_(self.optimizer)
            gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
            # one host sync for both (decision): a non-finite loss with finite gradients (a loss
            # term over an empty set) is skipped too, instead of logging null losses as steps
            finite_loss, finite = (bool(v) for v in torch.stack(
                [torch.isfinite(losses["loss"].detach()).all(), torch.isfinite(gnorm)]).tolist())
            if finite_loss and (self.scaler.is_enabled() or finite):
                self.scaler.step(self.optimizer)  # skips by itself on inf/nan when enabled
                self.scaler.update()
                self.scheduler.step()
                if self.teacher is not None:
                    momentum = self.ema_momentum(self.step)
                    self.teacher.update(_unwrap(self.model), decay=momentum)
                    extra["ema_momentum"] = momentum
            else:
                what = "loss" if not finite_loss else "gradient norm"
                log.warning("step %d: non-finite %s, step skipped", self.step + 1, what)
                self.optimizer.zero_grad(set_to_none=True)
                if self.scaler.is_enabled():
                    self.scaler.update()  # unscale_ ran: the scaler must close this step
            finite = finite and finite_loss
        self.step += 1
        # every logged value in ONE device -> host copy (a float() per loss term was a sync
        # each, about 30 a step with deep supervision, in a step that is host-bound on the GPU)
        keys = list(losses)
        values = torch.stack([*(losses[k].detach().float() for k in keys), gnorm.detach().float()]).tolist()
        rec = dict(zip(keys, values[:-1]))
        rec.update(extra, grad_norm=values[-1], lr=self.scheduler.get_last_lr()[0], skipped=not finite)
        return rec

    def ema_momentum(self, step: int) -> float:
        """The teacher's momentum for the update after optimiser step ``step`` (0-based)."""
        cfg = self.config
        return ema_momentum(step, max(cfg.steps, 1), base=cfg.ema_decay, final=cfg.ema_decay_final,
                            schedule=cfg.ema_schedule)

    # -- the loop ---------------------------------------------------------------------------------
    def _should_stop(self, t0: float) -> bool:
        """True once ``max_minutes`` is spent or a signal asked to stop; every process gets rank
        0's answer, checked at log intervals when distributed (a broadcast per step would cost a
        sync per step)."""
        budget = self.config.max_minutes
        spent = self._stop is not None or (budget is not None and time.perf_counter() - t0 >= 60.0 * budget)
        if self.dist.world == 1:
            return spent
        if self.step % self.config.log_interval != 0:
            return False
        flag = torch.tensor([float(spent)], device=self.device if dist.get_backend() == "nccl" else "cpu")
        dist.broadcast(flag, src=0)
        return bool(flag.item())

    @contextlib.contextmanager
    def _stop_on_signals(self):
        """SIGINT / SIGTERM ask the loop to stop after the current step (see the module docstring);
        a second one gets the handler that was there before. Only in the main thread (Python's rule)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def ask(signum, frame):
            name = signal.Signals(signum).name
            for s, h in previous.items():
                signal.signal(s, h)
            self._stop = name
            if self.dist.main:
                print(f"twins-rt train: {name}: stopping after step {self.step + 1} to write a checkpoint "
                      f"(send it again to stop at once, keeping the last checkpoint written)", flush=True)

        for s in previous:
            signal.signal(s, ask)
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    def loader(self) -> torch.utils.data.DataLoader:
        """The batches of steps ``self.step .. config.steps - 1`` (see :class:`StepBatches`)."""
        cfg = self.config
        batches = StepBatches(self.dataset, batch_size=cfg.batch_size, seed=cfg.seed, rank=self.dist.rank,
                              world=self.dist.world, crop=cfg.crop, mode=cfg.mode)
        return torch.utils.data.DataLoader(
            batches, batch_size=None, sampler=range(self.step, cfg.steps), num_workers=self.num_workers,
            collate_fn=_identity, pin_memory=self.device.type == "cuda", worker_init_fn=_ignore_sigint,
            generator=torch.Generator(),  # a private generator: creating the iterator must not draw from the global RNG
        )

    def run(self) -> TrainResult:
        """The loop from ``self.step`` to ``config.steps`` (or until ``max_minutes`` or a signal);
        releases the run folder's lock when it ends."""
        try:
            with self._stop_on_signals():
                return self._run()
        finally:
            self.close()

    def _run(self) -> TrainResult:
        from tqdm import tqdm

        cfg = self.config
        main = self.dist.main
        ckpt_path = self.out_dir / "checkpoint_last.pt"
        log_path = self.out_dir / "log.jsonl"
        curve_path = self.out_dir / "loss_curve.png"
        logger = JsonlLog(log_path, resume_step=self.step if cfg.resume else None) if main else None
        loader = self.loader()
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not (main and cfg.progress), desc=f"train ({cfg.mode})", dynamic_ncols=True)
        acc: dict[str, list[float]] = {}
        skipped: list[int] = []
        last: dict = {}
        t0, start_step = time.perf_counter(), self.step  # time and start_step: this process's (see logs)
        for batch in loader:
            rec = self.train_step(batch)
            if rec["skipped"]:
                skipped.append(self.step)
            for k, v in rec.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    acc.setdefault(k, []).append(v)
            bar.update(1)
            bar.set_postfix(loss=f"{rec['loss']:.4f}")
            stop = self._should_stop(t0)
            if self.step % cfg.log_interval == 0 or self.step == cfg.steps or stop:
                # pairs_per_s over the interval since the previous record (or since the loop began)
                since_step, since_time = last.get("step", start_step), last.get("time", 0.0)
                last = {k: _finite_mean(v) for k, v in acc.items()}
                now = time.perf_counter() - t0
                pairs = (self.step - since_step) * cfg.batch_size * self.dist.world
                last.update(step=self.step, time=now, start_step=start_step, skipped=len(skipped),
                            pairs_per_s=pairs / max(now - since_time, 1e-9))
                if skipped:
                    last["skipped_steps"] = list(skipped)
                if logger is not None:
                    logger.write(last)
                acc, skipped = {}, []
            if self.step % cfg.checkpoint_interval == 0 and self.step != cfg.steps:
                self.save(ckpt_path)
                if main:
                    plot_loss_curve(log_path, curve_path)
            if cfg.keep_every and self.step % cfg.keep_every == 0:
                self.save(self.out_dir / f"checkpoint_{self.step:07d}.pt")
            if stop:
                if main and self._stop is None:
                    bar.write(f"train: max_minutes={cfg.max_minutes:g} spent after step {self.step} of {cfg.steps}")
                break
        bar.close()
        saved = self.save(ckpt_path)
        if main:
            plot_loss_curve(log_path, curve_path)
            if self._stop is not None:
                print(f"twins-rt train: stopped by {self._stop} at step {self.step} of {cfg.steps}; checkpoint "
                      f"{ckpt_path}; resume with: twins-rt train --resume {ckpt_path}", flush=True)
        if self.dist.created:
            dist.destroy_process_group()
        return TrainResult(steps=self.step, last=last, checkpoint=saved, log=log_path if main else None,
                           curve=curve_path if main else None, interrupted=self._stop)


def _ignore_sigint(worker_id: int) -> None:
    """Data-loader workers leave SIGINT to the main process (see the module docstring)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _finite_mean(values: list[float]) -> float:
    """Mean over the finite values (a skipped step's NaN loss does not hide the interval); NaN if none."""
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def load_init(model: nn.Module, path: str | Path, *, init_from: str = "teacher") -> str:
    """Load ``--init`` weights into ``model``; returns which entry was loaded (``"teacher"`` or ``"model"``).

    ``init_from="teacher"`` takes the checkpoint's EMA teacher when it has one (a semi run),
    else its model; ``"student"`` always its model (see :mod:`twins_rt.train.config`).
    """
    if init_from not in ("teacher", "student"):
        raise ConfigError(f"TrainConfig.init_from: expected 'teacher' or 'student', got {init_from!r}")
    if Path(path).suffix == ".safetensors":
        # an export: its checksum and metadata checked as eval checks them (torch.load reads
        # safetensors files too, and would take a flipped byte or a tampered config silently)
        from twins_rt.weights import spec_from_metadata

        tensors, meta = read_safetensors_with_meta(Path(path))
        spec_from_metadata(meta, path)
        state = {"model": tensors}
    else:
        state = load_checkpoint(path)
    for name, t in model_state(state).items():
        if torch.is_tensor(t) and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"--init {path}: weight {name!r} holds NaN or Inf values; refused")
    teacher = state.get("teacher")
    if init_from == "teacher" and isinstance(teacher, dict) and teacher:
        load_state_checked(model, teacher, f"--init {path} (its EMA teacher, --init-from teacher)")
        which = "teacher"
    else:
        load_state_checked(model, model_state(state), f"--init {path}")
        which = "model"
    log.info("--init %s: loaded its %s weights (--init-from %s)", path, which, init_from)
    return which


RUN_FILES = ("checkpoint_last.pt", "log.jsonl")


def check_out_dir(config: TrainConfig) -> tuple[list[Path], RunLock | None]:
    """Refuse an ``out_dir`` that holds a run unless resuming or ``overwrite``; refuse one that
    cannot be written (a file in the way, a read-only folder), naming it. Creates it and takes
    its run lock (rank 0; others get ``None``); returns the folders it created and the lock."""
    out = Path(config.out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"TrainConfig.out_dir: {out} exists and is not a folder")
    rank = int(os.environ.get("RANK", "0"))
    # rank 0 holds the lock of a DDP run's folder, and the other ranks write into it too
    running = holder(out) if rank == 0 and out.is_dir() else None
    if running is not None:  # before the contents: a live run is the reason, not its files
        raise OutputExistsError(f"TrainConfig.out_dir: {out} is in use by another run (pid {running}); "
                                f"wait for it to end or choose another --out")
    held = [n for n in RUN_FILES if (out / n).is_file() and (out / n).stat().st_size > 0]
    if held and config.resume is None and not config.overwrite:
        if "checkpoint_last.pt" not in held:  # e.g. stopped by a full disk before its first checkpoint
            raise OutputExistsError(
                f"TrainConfig.out_dir: {out} holds the log of a run that saved no checkpoint (log.jsonl), so "
                f"there is nothing to resume; pass --overwrite to start again there, or another --out")
        raise OutputExistsError(
            f"TrainConfig.out_dir: {out} already holds a run ({', '.join(held)}); pass --resume "
            f"{out / 'checkpoint_last.pt'} to continue it, --overwrite to replace it, or another --out")
    try:
        created = make_dirs(out)
    except OSError as exc:
        raise OSError(exc.errno, f"TrainConfig.out_dir: cannot create the folder {out}: {exc.strerror or exc}") from exc
    if not os.access(out, os.W_OK):
        remove_empty_dirs(created)
        raise PermissionError(errno.EACCES, f"TrainConfig.out_dir: the folder {out} is not writable")
    if rank != 0:
        return created, None
    try:
        return created, RunLock(out, what="TrainConfig.out_dir")
    except OutputExistsError:
        remove_empty_dirs(created)
        raise


def train(config: TrainConfig, *, model: nn.Module | None = None, objective: Objective | None = None) -> TrainResult:
    """Train as ``config`` says (resuming from ``config.resume``); returns where the outputs are."""
    return Trainer(config, model=model, objective=objective).run()
