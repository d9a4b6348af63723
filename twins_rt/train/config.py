"""Typed training configuration (:class:`TrainConfig`), loadable from a TOML profile.

Defaults follow the paper (Sect. IV-B): AdamW lr 1e-4, eps 1e-8, weight decay 1e-5,
crops 512x256 (W x H), batch 2 in total. Decisions where the paper is silent:
- ``batch_size`` is per process (the paper: 2 GPUs x 1 = 2); ``steps`` counts optimiser steps.
- ``iters`` = 12 refinement iterations during training (the model's default K), sequence
  loss weights gamma = 0.9 as RAFT-Stereo; ``grad_clip`` = 1.0 (RAFT-Stereo's clip).
- ``schedule`` = ``"constant"`` (the paper fixes the learning rate); ``"onecycle"`` is
  RAFT-Stereo's linear one-cycle (1 % warm-up, linear decay) for comparison.
- ``ema_decay`` = 0.999 for the EMA teacher (semi-supervised mode only), fixed unless
  ``ema_schedule = "cosine"``: DINOv2's schedule, momentum from ``ema_decay`` at the first
  step along a half cosine to ``ema_decay_final`` (1.0) at ``steps`` (:mod:`twins_rt.train.ema`).
  The default stays constant: the paper cites DINOv2 for the EMA without giving a value.
- ``mode = "semi"`` needs ``init`` (the supervised teacher's weights) or ``resume``; without
  either the teacher would be a randomly initialised network producing the pseudo labels, so
  :class:`~twins_rt.train.loop.Trainer` refuses it (:meth:`TrainConfig.check_semi_start`) naming ``--init``.
  (A profile may say ``mode = "semi"`` without ``init``: the flag supplies it.)
- ``init_from`` = ``"teacher"``: which weights of an ``init`` checkpoint that holds an EMA
  teacher (one written in semi mode) start the run; a checkpoint without a teacher (supervised,
  or a bare state dict) gives its model either way. Teacher by default because of the paper's
  chain vKITTI2 (supervised) -> Cityscapes (semi) -> KITTI 2015 (semi; Sect. IV, ablation of the
  semi-supervised strategy, paradigm (iii)):
  the Cityscapes stage's EMA teacher is what produced its pseudo labels and is the averaged,
  better model (DINOv2 and mean-teacher methods evaluate the teacher); the KITTI 2015 stage's
  teacher and student both start from it, so its pseudo labels start from the best labeller
  the previous stage had. ``"student"`` restarts from the student's (last SGD) weights.
- ``semi_uncertainty`` = False: in semi mode the student's uncertainty (NLL + KL) is NOT trained
  against the pseudo labels. Its target would be the student-teacher disagreement on the
  pixels the teacher already trusts (the rest are masked out), not the error against ground
  truth that sigma is defined by (the Laplace scale of the residual, Sect. III-D); trained that way
  the head would only ever see small residuals and drift toward calling everything certain,
  and through the EMA that head becomes the teacher's, which selects the next pseudo labels.
  Kept at its supervised state (the teacher's head then stays it too), sigma keeps the
  ranking it learnt from real errors, which is all the per-image quantile threshold tau uses.
  ``semi_uncertainty = True`` trains it on the pseudo labels (the earlier behaviour).
- ``alpha`` = 0.5: tau is the median of each uncertainty map (half the pixels kept); the
  paper tunes alpha in its supplement without giving the value here.
- Checkpoints: ``out_dir/checkpoint_last.pt`` every ``checkpoint_interval`` steps and at the
  end; with ``keep_every`` also ``out_dir/checkpoint_<step>.pt`` every ``keep_every`` steps.
- ``num_workers`` = None (auto, decision): 0 on the CPU (the tests, where workers only add
  start-up time), ``min(8, cores - 1)`` on CUDA: rendering and augmenting a 512x256 pair
  takes tens of ms of CPU, as long as a GPU step of Tiny, so the main process must not do
  it (decision D-33; ``benchmarks/train_profile.py``).
- ``compile`` = False: True runs the student's forward (and through AOTAutograd its
  backward) through ``torch.compile``; the kernels are ``torch.library`` custom ops, so the
  model traces as one graph. The loss (Hungarian matching on the host) and the teacher stay
  eager. For the host-bound step that the training profile found (the GPU busy about a quarter
  of a Tiny step); the first step pays the compile (about 2 minutes for the inference
  forward on the H100 machine). Checkpoints hold the uncompiled module's state either way.
- ``cudnn_benchmark`` = True: on CUDA the trainer sets ``torch.backends.cudnn.benchmark``
  (decision: the crops are fixed, so cuDNN times its algorithms once per shape on the first
  step and keeps the fastest; training is not bitwise deterministic on CUDA either way).
- ``loss_options`` go to ``TwinsLoss`` (e.g. ``{"num_points": 1024}`` for small crops).
- ``max_minutes``: a wall-clock budget; when it is spent the run stops after the current
  step exactly as if ``steps`` had been reached (final log record, checkpoint, curve), and
  ``--resume`` continues it. ``None`` = no budget. Checked every step on one process; with
  several processes rank 0 decides and the others follow (one broadcast per log interval).
- ``amp`` applies on CUDA only, in bfloat16 unless ``amp_dtype = "float16"`` (then with a
  GradScaler); on CPU training runs in float32.
- SyntheticScenes are rendered at the crop size unless ``data.options`` gives a ``size``
  (decision D-20: the paper's 256x512 crop is larger than the scenes' own 128x256 default, so
  ``twins-rt train`` with default settings stopped in RandomCrop). Rendered scenes have no
  natural size, the crop is the paper's for every dataset, so the scenes follow the crop
  (the random crop is then the whole scene); the size is written into ``data.options``, so
  checkpoints and ``twins-rt eval`` see it. An explicit ``size`` smaller than the crop is
  refused by ``validate`` naming both.
- Every field is checked at construction (:meth:`TrainConfig.validate`): type, range and
  finiteness, raising :class:`~twins_rt.errors.ConfigError` (a ``ValueError``) that names
  the field, what was expected and what came. ``[model]`` / ``[data]`` tables and
  ``model.options`` (TwinsConfig fields) with unknown keys or values of the wrong type are
  refused the same way.
- ``out_dir`` holding a run (``checkpoint_last.pt`` or a non-empty ``log.jsonl``) is refused
  unless ``resume`` is given (continue it) or ``overwrite = True`` (replace it).
- ``resume`` with a new ``lr`` / ``weight_decay`` / ``eps``: the config wins. The optimiser
  moments, the step and the schedule position come from the checkpoint; the hyperparameters
  are this config's (the schedule is applied to the new ``lr``), and the log records them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from twins_rt._files import read_toml
from twins_rt._hints import describe_hint, fits_hint
from twins_rt._hints import is_finite_real as _finite
from twins_rt._hints import is_int as _is_int
from twins_rt._limits import MAX_BATCH, MAX_ITERS, MAX_SIDE, MIN_ITERS
from twins_rt._names import GEOMETRIES
from twins_rt.data.registry import DATASETS, DataConfig
from twins_rt.errors import ConfigError
from twins_rt.train.ema import EMA_SCHEDULES

MODES = ("supervised", "semi")
INIT_FROM = ("teacher", "student")


def _need(ok: bool, name: str, expected: str, got) -> None:
    if not ok:
        raise ConfigError(f"{name}: expected {expected}, got {got!r}")


def _is_real(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _table(value, cls, name: str):
    """A ``[model]`` / ``[data]`` table (dict) -> ``cls``; unknown keys are refused by name."""
    if isinstance(value, cls):
        return value
    _need(isinstance(value, dict), name, f"a {cls.__name__} or a table of its fields", value)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ConfigError(f"{name}: unknown key(s) {unknown}; valid: {sorted(known)}")
    return cls(**value)


def validate_data_config(d: DataConfig, p: str = "DataConfig") -> None:
    """Types of every :class:`DataConfig` field (the dataset checks its own options)."""
    _need(d.name in DATASETS, f"{p}.name", f"one of {DATASETS}", d.name)
    _need(d.root is None or (isinstance(d.root, str) and d.root.strip() != ""), f"{p}.root",
          "None or a folder path", d.root)
    _need(isinstance(d.split, str), f"{p}.split", "'train', 'val', 'all' or 'test'", d.split)
    _need(d.task in GEOMETRIES, f"{p}.task", "'stereo' or 'flow'", d.task)
    for key in ("semantic", "instances"):
        _need(isinstance(getattr(d, key), bool), f"{p}.{key}", "true or false", getattr(d, key))
    _need(d.geometry_labels is None or isinstance(d.geometry_labels, bool), f"{p}.geometry_labels",
          "None, true or false", d.geometry_labels)
    _need(isinstance(d.options, dict), f"{p}.options", "a table of dataset arguments", d.options)


@dataclass
class ModelConfig:
    """Arguments of :func:`twins_rt.create_model`; ``options`` holds any other TwinsConfig field
    (small-model knobs for tests: ``decoder_layers``, ``num_queries``, ``decoder_dim``, ...).
    ``num_classes = None`` takes the dataset's number of classes."""

    backbone: str = "tiny"
    geometry: str = "stereo"
    parsing: str = "semantic"
    num_classes: int | None = None
    backend: str | None = None
    iters: int = 12
    options: dict = field(default_factory=dict)

    def validate(self, prefix: str = "ModelConfig") -> None:
        """Types and ranges of every field; ``options`` keys and value types against TwinsConfig."""
        from twins_rt.models.config import TwinsConfig

        for key in ("backbone", "geometry", "parsing"):
            _need(isinstance(getattr(self, key), str), f"{prefix}.{key}", "a string", getattr(self, key))
        _need(self.geometry in GEOMETRIES, f"{prefix}.geometry", "'stereo' or 'flow'", self.geometry)
        _need(self.parsing in ("semantic", "instance"), f"{prefix}.parsing", "'semantic' or 'instance'", self.parsing)
        _need(self.num_classes is None or (_is_int(self.num_classes) and self.num_classes >= 1), f"{prefix}.num_classes",
              "None or an integer >= 1", self.num_classes)
        _need(self.backend is None or isinstance(self.backend, str), f"{prefix}.backend", "None or a backend name", self.backend)
        _need(_is_int(self.iters) and MIN_ITERS <= self.iters <= MAX_ITERS, f"{prefix}.iters",
              f"an integer in [{MIN_ITERS}, {MAX_ITERS}] (the uncertainty compares iterations)", self.iters)
        _need(isinstance(self.options, dict), f"{prefix}.options", "a table of TwinsConfig fields", self.options)
        hints = {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
                 for f in fields(TwinsConfig)}
        own = {"backbone", "geometry", "parsing", "num_classes", "backend"}
        unknown = sorted(k for k in self.options if k not in hints or k in own)
        if unknown:
            raise ConfigError(f"{prefix}.options: unknown key(s) {unknown} (--model-opt); valid: "
                              f"{sorted(set(hints) - own)}; backbone, geometry, parsing, num_classes and backend "
                              "are fields of their own")
        for k, v in self.options.items():
            hint = hints[k]
            what = "a path string or None" if k == "pretrained" else describe_hint(hint)
            _need(fits_hint(v, hint), f"{prefix}.options.{k} (--model-opt)", what, v)


@dataclass
class TrainConfig:
    """Everything :func:`twins_rt.train.train` needs (see the module docstring for defaults)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    mode: str = "supervised"
    steps: int = 1000
    max_minutes: float | None = None
    batch_size: int = 1
    lr: float = 1e-4
    weight_decay: float = 1e-5
    eps: float = 1e-8
    schedule: str = "constant"
    grad_clip: float = 1.0
    crop: tuple[int, int] | None = (256, 512)
    alpha: float = 0.5
    ema_decay: float = 0.999
    ema_schedule: str = "constant"
    ema_decay_final: float = 1.0
    semi_uncertainty: bool = False
    amp: bool = True
    amp_dtype: str = "bfloat16"
    geometry_weight: float = 1.0
    uncertainty_weight: float = 1.0
    parsing_weight: float = 1.0
    loss_options: dict = field(default_factory=dict)
    out_dir: str = "runs/train"
    resume: str | None = None
    init: str | None = None
    init_from: str = "teacher"
    log_interval: int = 10
    checkpoint_interval: int = 500
    keep_every: int | None = None
    seed: int = 0
    num_workers: int | None = None
    device: str | None = None
    progress: bool = True
    compile: bool = False
    cudnn_benchmark: bool = True
    find_unused_parameters: bool = True
    overwrite: bool = False

    def __post_init__(self) -> None:
        self.model = _table(self.model, ModelConfig, "TrainConfig.model")
        self.data = _table(self.data, DataConfig, "TrainConfig.data")
        if self.crop is not None:
            _need(isinstance(self.crop, (list, tuple)) and len(self.crop) == 2 and all(_is_int(c) for c in self.crop),
                  "TrainConfig.crop", "None or (H, W), two integers", self.crop)
            self.crop = (int(self.crop[0]), int(self.crop[1]))
            _need(max(self.crop) <= MAX_SIDE, "TrainConfig.crop", f"(H, W) with sides of at most {MAX_SIDE}", self.crop)
        if self.data.name == "synthetic" and self.crop is not None and "size" not in self.data.options:
            # rendered scenes follow the crop (module docstring); a copy, the caller's DataConfig is untouched
            self.data = replace(self.data, options={**self.data.options, "size": list(self.crop)})
        self.validate()

    def validate(self) -> None:
        def need(ok: bool, name: str, expected: str, got) -> None:
            _need(ok, f"TrainConfig.{name}", expected, got)

        def integer(name: str, minimum: int, *, optional: bool = False) -> None:
            v = getattr(self, name)
            need((optional and v is None) or (_is_int(v) and v >= minimum), name,
                 ("None or " if optional else "") + f"an integer >= {minimum}", v)

        def real(name: str, lo: float, *, lo_open: bool, hi: float | None = None, hi_open: bool = False,
                 optional: bool = False) -> None:
            v = getattr(self, name)
            if optional and v is None:
                return
            ok = _finite(v) and (v > lo if lo_open else v >= lo)
            if hi is not None:
                ok = ok and (v < hi if hi_open else v <= hi)
            rng = f"{'>' if lo_open else '>='} {lo:g}" if hi is None else \
                f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            need(ok, name, ("None or " if optional else "") + f"a finite number {rng}", v)

        def flag(name: str) -> None:
            need(isinstance(getattr(self, name), bool), name, "true or false", getattr(self, name))

        def text(name: str, *, optional: bool = False) -> None:
            v = getattr(self, name)
            need((optional and v is None) or (isinstance(v, str) and v.strip() != ""), name,
                 ("None or " if optional else "") + "a non-empty string", v)

        need(self.mode in MODES, "mode", f"one of {MODES}", self.mode)
        integer("steps", 1)  # a run of 0 steps would train nothing and still write a checkpoint
        real("max_minutes", 0.0, lo_open=True, optional=True)
        integer("batch_size", 1)
        need(self.batch_size <= MAX_BATCH, "batch_size", f"an integer in [1, {MAX_BATCH}]", self.batch_size)
        real("lr", 0.0, lo_open=True)
        real("weight_decay", 0.0, lo_open=False)
        real("eps", 0.0, lo_open=True)
        need(self.schedule in ("constant", "onecycle"), "schedule", "'constant' or 'onecycle'", self.schedule)
        real("grad_clip", 0.0, lo_open=True)
        real("alpha", 0.0, lo_open=False, hi=1.0, hi_open=True)
        real("ema_decay", 0.0, lo_open=False, hi=1.0)
        need(self.ema_schedule in EMA_SCHEDULES, "ema_schedule", f"one of {EMA_SCHEDULES}", self.ema_schedule)
        real("ema_decay_final", 0.0, lo_open=False, hi=1.0)
        if self.ema_schedule == "cosine":
            need(self.ema_decay_final >= self.ema_decay, "ema_decay_final",
                 f"a value >= ema_decay = {self.ema_decay:g} (the cosine schedule rises from ema_decay to it)",
                 self.ema_decay_final)
        flag("semi_uncertainty")
        flag("amp")
        need(self.amp_dtype in ("bfloat16", "float16"), "amp_dtype", "'bfloat16' or 'float16'", self.amp_dtype)
        for name in ("geometry_weight", "uncertainty_weight", "parsing_weight"):
            real(name, 0.0, lo_open=False)
        need(isinstance(self.loss_options, dict), "loss_options", "a table of TwinsLoss arguments", self.loss_options)
        from twins_rt.train.losses import check_loss_options  # imports torch: only once the types are right

        check_loss_options(self.loss_options)
        text("out_dir")
        text("resume", optional=True)
        text("init", optional=True)
        need(self.init_from in INIT_FROM, "init_from", f"one of {INIT_FROM}", self.init_from)
        integer("log_interval", 1)
        integer("checkpoint_interval", 1)
        integer("keep_every", 1, optional=True)
        need(_is_int(self.seed) and 0 <= self.seed < 2**32, "seed", "an integer in [0, 2**32)", self.seed)
        need(self.num_workers is None or (_is_int(self.num_workers) and self.num_workers >= 0), "num_workers",
             "None (auto) or an integer >= 0", self.num_workers)
        text("device", optional=True)
        if self.device is not None:
            dev = self.device.split(":", 1)
            need(dev[0] in ("cpu", "cuda") and (len(dev) == 1 or dev[1].isdigit()), "device",
                 "None, 'cpu', 'cuda' or 'cuda:N'", self.device)
        for name in ("progress", "find_unused_parameters", "overwrite", "compile", "cudnn_benchmark"):
            flag(name)
        self.model.validate("TrainConfig.model")
        self._validate_data()
        need(self.crop is None or (self.crop[0] > 0 and self.crop[1] > 0 and self.crop[0] % 32 == 0
                                   and self.crop[1] % 32 == 0), "crop",
             "None or (H, W), positive multiples of 32", self.crop)
        size = self.data.options.get("size") if self.data.name == "synthetic" else None
        if self.crop is not None and isinstance(size, (list, tuple)) and all(_is_int(v) for v in size):
            # a malformed size is the dataset's own one-line error (data.registry.build)
            size = tuple(size)
            need(len(size) == 2 and self.crop[0] <= size[0] and self.crop[1] <= size[1], "crop",
                 f"(H, W) at most the synthetic scene size data.options.size = {size}", self.crop)
        need(self.model.geometry == self.data.task, "model.geometry", f"the data task {self.data.task!r}", self.model.geometry)

    def check_semi_start(self) -> None:
        """Refuse ``mode = "semi"`` without ``init`` or ``resume`` (a random teacher); see the module docstring."""
        if self.mode == "semi" and self.init is None and self.resume is None:
            raise ConfigError(
                "TrainConfig.init: --mode semi needs --init <checkpoint> (the supervised pre-training run whose "
                "weights start the teacher and the student, e.g. runs/sup/checkpoint_last.pt) or --resume "
                "<semi checkpoint>; got neither, which would train against a randomly initialised teacher")

    def _validate_data(self) -> None:
        validate_data_config(self.data, "TrainConfig.data")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["crop"] = list(self.crop) if self.crop is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"TrainConfig: unknown fields {unknown}; valid: {sorted(known)}")
        return cls(**d)

    @classmethod
    def from_toml(cls, path: str | Path) -> "TrainConfig":
        path = resolve_train_profile(path)
        """Load a profile: top-level fields plus ``[model]``, ``[model.options]``, ``[data]`` tables."""
        d = read_toml(path, label=str(path), error=ConfigError)
        try:
            return cls.from_dict(d)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc


#: the training profiles that ship with the package (``twins_rt/train/profiles/*.toml``)
PROFILES_DIR = Path(__file__).resolve().parent / "profiles"


def shipped_train_profiles() -> list[str]:
    """Names of the shipped training profiles (``--config NAME``)."""
    return sorted(p.stem for p in PROFILES_DIR.glob("*.toml"))


def resolve_train_profile(name_or_path: str | Path) -> Path:
    """A training profile by path, or by the name of a shipped one (``quickstart_cpu``, with or
    without ``.toml``). Decision: a path that exists wins; a bare name (no folder) is looked up
    among the shipped profiles; anything else is one error listing the shipped names."""
    path = Path(name_or_path)
    if path.exists() or len(path.parts) > 1:
        return path
    shipped = PROFILES_DIR / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    if shipped.is_file():
        return shipped
    raise ConfigError(f"--config {name_or_path}: no such file, nor a shipped training profile; shipped: "
                      f"{', '.join(shipped_train_profiles())}")
