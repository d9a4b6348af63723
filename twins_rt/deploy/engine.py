"""The inference engine a deployment profile describes, and the fast path it can take.

:class:`InferenceEngine` builds the model of a :class:`~twins_rt.deploy.DeployProfile`
and runs ``model(target, source, iters)`` the way the profile asks:

- precision ``fp16`` / ``bf16``: ``torch.autocast`` around the whole forward, so every
  convolution and matmul runs in half precision with float32 accumulation, while the
  numerically delicate parts stay float32 (the correlation and its coordinates when the
  model's ``corr_fp32`` is on, normalisations, softmax); ``fp32`` runs without autocast
  and with TF32 off, the reference.
- ``backends``: per-op backend choices, written into the model's per-op table
  (``TwinsModel.set_op_backends``; strict: a named backend that cannot run raises). This
  replaces a ``set_backend`` made on a model passed in (the profile decides); a model
  without that method gets them through :func:`twins_rt.ops.op_backends`.
- ``fused_lookup``: the model's ``corr_impl = "fused"`` (no volume) or ``"volume"``.
- half precision also stores the convolution / linear weights in the autocast dtype once
  (:func:`twins_rt.deploy.precision.precast_weights`, bit-identical to autocast's own
  per-call casts, which a CUDA graph would otherwise replay at every layer call); a model
  passed in is copied first, so the caller's float32 model is left as it was.
- ``channels_last``: model and inputs in channels-last memory format.
- ``kernels``: the profile's ``[kernels]`` switches (:mod:`twins_rt.kernel_config`),
  overriding their ``TWINS_RT_*`` variables inside the engine's calls (entered with the
  other contexts, restored after). A ``tile_block_dim`` / ``warp_mathdx`` that differs from
  what this process's Warp modules were loaded with is refused when the engine is built.
- ``cudnn_benchmark`` (default on): ``torch.backends.cudnn.benchmark`` inside the engine's
  calls only (entered with the other contexts, restored after), CUDA only.
- ``compile``: ``torch.compile`` of the forward (``mode="max-autotune-no-cudagraphs"`` is
  not used: compile time must stay short; the default mode), static shapes (``dynamic=False``):
  one compile per input shape. ``compile_freezing`` turns on inductor's freezing (weights
  folded into the graph as constants; inference only). Decision: the engine sets
  ``torch._inductor.config.freezing`` around its own calls (:func:`_compile_config`), as
  well as passing the option: dynamo lifts parameters as constants only when that global
  flag is on when it traces (the first call), and ``options={"freezing": True}`` alone
  left them graph inputs (measured on torch 2.14: a weight changed after the first call
  changed the compiled output). Around its calls the engine also raises dynamo's
  recompile limit to :data:`RECOMPILE_LIMIT` and makes hitting it an error: dynamo counts
  compiled entries per function, not per model, so a process's engines (``tune``'s trials,
  a profile run's shapes) add up, and past the default 8 it would run the function eagerly
  without a word, under a row labelled compiled.
- ``compile_cache``: a folder of compile artefacts per profile and card
  (:mod:`twins_rt.deploy.compile_cache`), loaded before the first compile and saved after the
  first call of each input shape, so a deployment's next start skips the cold compile.
- ``aot_package``: a folder of AOTInductor packages of the compiled forward
  (:mod:`twins_rt.deploy.aot_package`, decision D-54), one per input shape, loaded instead of
  compiling, or built at a shape's first call when the folder has none; it replaces
  ``torch.compile`` (whole-forward profiles only) and cannot be combined with a compile cache.
  Given a :class:`DeferredModel` (``infer --aot-package`` does), the engine keys the package
  by the model's configuration and its weights' checksum and builds the model only when it
  needs it (a shape without a package, :meth:`InferenceEngine.eager`), so a start whose
  package loads imports neither the model's modules nor timm (decision D-74).
- ``cuda_graph``: the whole forward, refinement loop included, captured once per input
  shape into a CUDA graph with static input buffers; a call copies the inputs in and
  replays. Warp kernels launch on torch's current stream, so they are captured with the
  rest; nothing in the forward synchronises with the host. Outputs of a replay live in
  the graph's static buffers and are overwritten by the next call (use ``clone=True`` to
  keep them).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import json
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from twins_rt import kernel_config, ops
from twins_rt._numerics import strict_fp32
from twins_rt._state import read_state_dict
from twins_rt.deploy.capture import capture_graph
from twins_rt.deploy.precision import precast_weights
from twins_rt.deploy.profile import DeployProfile

_DTYPES = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}


def load_weights(model: nn.Module, path: str | Path) -> None:
    """Load a state dict (``.pt``/``.pth`` through ``weights_only=True``, or ``.safetensors``).

    A training checkpoint (a dict with a ``"model"`` entry) is accepted too. Missing or
    unexpected keys raise ``ValueError`` listing a few of them.
    """
    state = read_state_dict(path)
    result = model.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(f"{path}: weights do not match the model: missing {result.missing_keys[:5]}, "
                         f"unexpected {result.unexpected_keys[:5]}")


@dataclasses.dataclass(frozen=True)
class DeferredModel:
    """A model the engine builds only when it needs one (D-74): ``build()`` makes it, its weights
    loaded; ``config`` is the :class:`~twins_rt.models.TwinsConfig` it will have and
    ``weights_checksum`` the checksum of the weights it will hold (``_state.state_checksum``
    of the file's state dict): with an AOT package those two stand for the model in the
    package's key, so a process whose package loads never builds it."""

    build: Callable[[], nn.Module]
    config: object
    weights_checksum: str


def model_config(profile: DeployProfile, **overrides):
    """The :class:`~twins_rt.models.TwinsConfig` of :func:`build_model`'s model, without building it."""
    from twins_rt.models.config import TwinsConfig

    return TwinsConfig(**_model_kwargs(profile, overrides))


def _model_kwargs(profile: DeployProfile, overrides: dict) -> dict:
    kwargs = dict(backbone=profile.backbone, geometry=profile.geometry, parsing=profile.parsing,
                  num_classes=profile.num_classes, backend=None)
    kwargs.update(overrides)  # e.g. small decoders in tests; the profile's corr_impl wins below
    kwargs["corr_impl"] = "fused" if profile.fused_lookup else "volume"
    return kwargs


def build_model(profile: DeployProfile, **overrides) -> nn.Module:
    """The model a profile names (random init unless weights are loaded later).

    ``overrides`` are extra :class:`~twins_rt.models.TwinsConfig` fields (tests use tiny
    decoders and timm's ``atto`` backbone); ``fused_lookup`` always decides ``corr_impl``.
    """
    from twins_rt import create_model

    return create_model(**_model_kwargs(profile, overrides))


class InferenceEngine:
    """Runs one deployment profile on one device. Call with ``(target, source)`` batches."""

    def __init__(self, profile: DeployProfile, *, model: nn.Module | DeferredModel | None = None,
                 weights: str | Path | None = None,
                 device: str | torch.device | None = None, model_overrides: dict | None = None,
                 precast: bool = True, compile_cache: str | Path | None = None,
                 aot_package: str | Path | None = None) -> None:
        self.profile = profile
        self.device = torch.device(device or profile.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"profile {profile.name!r} asks for device 'cuda', but torch sees no CUDA device; "
                               "use a CPU profile (the shipped one by name: cpu-tiny) or --device cpu")
        if profile.cuda_graph and self.device.type != "cuda":
            raise ValueError(f"profile {profile.name!r}: cuda_graph needs a CUDA device, got {self.device}")
        try:  # a [kernels] switch this process can no longer change fails here, not at the first call
            with kernel_config.kernel_config(**profile.kernels):
                pass
        except kernel_config.KernelConfigError as exc:
            raise ValueError(f"profile {profile.name!r}: [kernels] {exc}") from None
        self.dtype = _DTYPES[profile.precision]
        if self.dtype is torch.float16 and self.device.type == "cpu":
            raise ValueError(f"profile {profile.name!r}: precision fp16 is not supported on the CPU (use bf16)")
        self.precast = bool(precast and self.dtype is not None)
        self.memory_format = torch.channels_last if profile.channels_last else torch.contiguous_format
        self._backend_scope = profile.backends
        self._model: nn.Module | None = None
        self._deferred = model if isinstance(model, DeferredModel) else None
        if self._deferred is not None:
            if weights is not None:
                raise ValueError("a DeferredModel loads its own weights; give weights= or a DeferredModel, not both")
            if aot_package is None:  # only an AOT package's key can stand for the model: built now
                self._build_deferred()
        else:
            shared = model is not None
            model = model if shared else build_model(profile, **(model_overrides or {}))
            if weights is not None:
                load_weights(model, weights)
            if self.precast and shared:
                model = copy.deepcopy(model)  # the caller's model stays float32 (tune shares one model)
            self._prepare_model(model)
        # torch.compile wraps the model call only: the contexts (inference mode, autocast, the
        # per-op backend choices) are entered outside the compiled region, where dynamo reads
        # them as guards (an autocast context entered inside a compiled function broke
        # dynamo's tracing in torch 2.14); the kernels are custom ops, so the model is one graph.
        # dynamic=False (decision): a deployment runs fixed shapes, and each shape gets its own
        # static compile (and CUDA graph); dynamo's automatic dynamic shapes would recompile the
        # whole model with a symbolic batch at the second batch size (on the H100 the batch-8
        # compile after batch 1 did not finish in 300 s; batch 1 alone took about 2 minutes)
        self._model_call = self._model
        # aot_package (twins_rt.deploy.aot_package, decision D-54): the compiled forward as an
        # AOTInductor package per input shape, loaded from the folder or built at the shape's
        # first call, in place of torch.compile
        self.aot = None
        self._aot_runners: dict[tuple, object] = {}
        self.aot_loaded: dict[tuple, bool] = {}  # input shape -> loaded (True) or built (False)
        if aot_package is not None:
            if not profile.compile or profile.compile_regions:
                raise ValueError(f"profile {profile.name!r}: an AOT package replaces the whole-forward compile; "
                                 "it needs compile = true and compile_regions = false")
            if compile_cache is not None:
                raise ValueError("give a compile cache or an AOT package, not both (the package is the compiled forward)")
            from twins_rt._state import state_checksum
            from twins_rt.deploy.aot_package import AotPackage
            from twins_rt.deploy.compile_cache import cache_key

            # a package holds the weights as constants and the model's configuration and the
            # trace-time backend choices baked in: all of them are part of its key (a deferred
            # model: its configuration, its weights' checksum and the precast, D-74)
            if self._deferred is not None:
                config = self._deferred.config
                weights_key = {"state": self._deferred.weights_checksum,
                               "precast": str(self.dtype) if self.precast else None}
            else:
                config = getattr(self._model, "config", None)
                weights_key = state_checksum(self._model.state_dict())
            arch = ({k: v for k, v in dataclasses.asdict(config).items() if k != "backend"}
                    if dataclasses.is_dataclass(config) else {})
            with kernel_config.kernel_config(**profile.kernels):
                switches = dataclasses.asdict(kernel_config.current())
            key = {**cache_key(profile, self.device, model=model_overrides),
                   "weights": weights_key, "config": arch, "switches": switches}
            self.aot = AotPackage(Path(aot_package), json.loads(json.dumps(key, default=str)), self.device)
        elif profile.compile:
            # compile_freezing: inductor's freezing pass (parameters become graph constants;
            # the model is inference-only here and its weights are not changed after this)
            options = {"freezing": True} if profile.compile_freezing else None
            if not profile.compile_regions:
                self._model_call = torch.compile(self._model, dynamic=False, options=options)
            elif hasattr(self.model, "with_compiled_regions"):
                self._model_call = self.model.with_compiled_regions(dynamic=False, options=options)
            else:
                raise ValueError(f"profile {profile.name!r}: compile_regions = true needs a model with "
                                 f"with_compiled_regions (a TwinsModel), got {type(self.model).__name__}")
        # compile_cache (twins_rt.deploy.compile_cache): the artefacts of this profile on this
        # card loaded before the first compile; what this process compiles saved after each
        # call that met a new input shape (a save holds the loaded pieces too: torch records hits)
        self.compile_cache = None
        self._cache_shapes: set[tuple] = set()
        self.cache_restored, self.cache_saved = False, None  # whether artefacts were loaded; the last file saved
        if compile_cache is not None:
            if not profile.compile:
                raise ValueError(f"profile {profile.name!r}: a compile cache needs compile = true (nothing to cache)")
            from twins_rt.deploy.compile_cache import CompileCache, cache_key

            self.compile_cache = CompileCache(Path(compile_cache), cache_key(profile, self.device, model=model_overrides))
            self.cache_restored = self.compile_cache.restore()
        # one captured graph per (input shape, dtype): (graph, static inputs, static outputs)
        self._graphs: dict[tuple, tuple[torch.cuda.CUDAGraph, tuple[torch.Tensor, torch.Tensor], dict]] = {}
        self._capture_stream: torch.cuda.Stream | None = None

    def _prepare_model(self, model: nn.Module) -> None:
        """The model on the device, in eval mode, precast, with the profile's backends and memory format."""
        self._model = model.eval().to(self.device)
        if self.precast:
            precast_weights(self._model, self.dtype)
        # the profile's [backends] reach the ops through the model's own per-op table (one
        # channel, models/_backends.py); a model without one gets them from ops.op_backends
        if hasattr(self._model, "set_op_backends"):
            self._model.set_op_backends(self.profile.backends)
            self._backend_scope = {}
        self._model.to(memory_format=self.memory_format)  # also undoes an earlier engine's channels-last

    @property
    def model(self) -> nn.Module:
        """The engine's model; a :class:`DeferredModel` is built here, at the first use (outside
        inference mode, whatever the caller is in: a parameter made inside it is an inference
        tensor, which a later export could not trace)."""
        if self._model is None:
            self._build_deferred()
        return self._model

    def _build_deferred(self) -> None:
        with torch.inference_mode(False):
            self._prepare_model(self._deferred.build())

    @property
    def model_built(self) -> bool:
        """Whether the model exists (a :class:`DeferredModel` is built at its first use only)."""
        return self._model is not None

    def postprocess(self, out: dict, image_size: tuple[int, int] | None = None) -> dict:
        """The model's ``postprocess`` of a forward's outputs; a deferred model that was never
        built (its package loaded) is not built for it: the configuration is all it reads."""
        if self._model is None:
            from twins_rt.models.mask2former import postprocess_outputs

            return postprocess_outputs(self._deferred.config, out, image_size)
        return self._model.postprocess(out, image_size)

    # ------------------------------------------------------------------ eager
    def _context(self, *, exporting: bool = False):
        """The profile's contexts around a call. ``exporting`` (an AOT package's build):
        ``no_grad`` instead of inference mode, which ``torch.export`` cannot trace through, and
        no autocast, which :class:`~twins_rt.deploy.aot_package.ExportedForward` enters inside
        the exported forward."""
        stack = contextlib.ExitStack()
        stack.enter_context(torch.no_grad() if exporting else torch.inference_mode())
        stack.enter_context(ops.op_backends(self._backend_scope))
        if self.profile.kernels:
            stack.enter_context(kernel_config.kernel_config(**self.profile.kernels))
        if self.device.type == "cuda":  # scoped to the engine's calls (the flag is process-wide)
            stack.enter_context(_cudnn_benchmark(self.profile.cudnn_benchmark))
        if self.dtype is not None and not exporting:
            # no autocast weight cache under CUDA graphs: casts made during capture must be
            # part of the graph, not cached tensors freed after it (PyTorch's graph notes)
            stack.enter_context(torch.autocast(self.device.type, dtype=self.dtype,
                                               cache_enabled=not self.profile.cuda_graph))
        elif self.dtype is None and self.device.type == "cuda":  # fp32 means fp32: no TF32 convolutions
            stack.enter_context(strict_fp32())
        return stack

    def eager(self, target: torch.Tensor, source: torch.Tensor) -> dict:
        """One forward of the uncompiled model in the profile's contexts, no graph (a
        reference for the compiled / captured paths)."""
        model = self.model  # a deferred model built before the contexts: their backends are then its own
        with self._context():
            return model(self._prepare(target, "target"), self._prepare(source, "source"), iters=self.profile.iters)

    def forward_uncaptured(self, target: torch.Tensor, source: torch.Tensor) -> dict:
        """One forward as the profile runs it (compiled when it compiles), without the CUDA
        graph: the same kernels a replay runs, launched one by one (what a profiler can see)."""
        return self._forward(self._prepare(target, "target"), self._prepare(source, "source"))

    def _forward(self, target: torch.Tensor, source: torch.Tensor) -> dict:
        if self.aot is not None:
            runner = self._aot_runner(target, source)
            with self._context():
                return runner(target, source)
        compiler = (_compile_config(freezing=self.profile.compile_freezing) if self.profile.compile
                    else contextlib.nullcontext())
        try:
            with self._context(), compiler:
                return self._model_call(target, source, iters=self.profile.iters)
        except _limit_hit_types() as e:  # only a compiled call raises these
            raise RecompileLimitError(
                f"profile {self.profile.name!r}: a compiled function of this process reached "
                f"{RECOMPILE_LIMIT} compiled versions (every engine's shapes, precisions and options "
                f"count); run fewer compiled configurations per process, or call "
                f"twins_rt.deploy.engine.reset_compiled() between them") from e

    def _aot_runner(self, target: torch.Tensor, source: torch.Tensor):
        """The package for this input shape: loaded from the folder, else exported and built
        (in :meth:`_context`'s export form: the profile's backends, kernel switches, cuDNN
        setting and autocast as the compiled forward has them; inductor's freezing
        pass, ``compile_freezing``, is not applied: a package holds the weights as constants
        whatever it says)."""
        shape = tuple(target.shape)
        if shape not in self._aot_runners:
            runner = self.aot.load(shape)
            self.aot_loaded[shape] = runner is not None
            if runner is None:
                from twins_rt.deploy.aot_package import ExportedForward

                wrapped = ExportedForward(self.model, device_type=self.device.type, dtype=self.dtype,
                                          iters=self.profile.iters)
                with self._context(exporting=True):
                    runner = self.aot.build(wrapped, (target, source))
            self._aot_runners[shape] = runner
        return self._aot_runners[shape]

    def _prepare(self, images: torch.Tensor, name: str) -> torch.Tensor:
        if not isinstance(images, torch.Tensor) or images.dim() != 4 or images.shape[1] != 3:
            got = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
            raise ValueError(f"{name} must be a (B, 3, H, W) tensor, got {got}")
        return images.to(self.device, torch.float32).contiguous(memory_format=self.memory_format)

    # ------------------------------------------------------------------ graph
    def _capture(self, target: torch.Tensor, source: torch.Tensor) -> tuple:
        """Warm up, then capture one forward on the engine's capture stream
        (:func:`twins_rt.deploy.capture.capture_graph`: one plain warm-up pass, one under
        ``torch.cuda.set_sync_debug_mode("error")`` so a forward that synchronises with the
        host fails there with its own traceback, Warp told about the capture)."""
        static_t, static_s = target.clone(), source.clone()
        if self._capture_stream is None:
            self._capture_stream = torch.cuda.Stream(device=self.device)
        cap = capture_graph(lambda: self._forward(static_t, static_s), device=self.device, warmup=1,
                            sync_check=True, stream=self._capture_stream,
                            what=f"profile {self.profile.name!r}", remedy="set cuda_graph = false")
        return cap.graph, (static_t, static_s), cap.output

    def __call__(self, target: torch.Tensor, source: torch.Tensor, *, clone: bool = False) -> dict:
        target, source = self._prepare(target, "target"), self._prepare(source, "source")
        if target.shape != source.shape:
            raise ValueError(f"source must have the shape of target {tuple(target.shape)}, got {tuple(source.shape)}")
        if not self.profile.cuda_graph:
            out = self._forward(target, source)
        else:
            key = (tuple(target.shape), target.dtype)
            if key not in self._graphs:
                self._graphs[key] = self._capture(target, source)
            graph, (static_t, static_s), out = self._graphs[key]
            static_t.copy_(target)
            static_s.copy_(source)
            graph.replay()
            out = _clone(out) if clone else out
        if self.compile_cache is not None and tuple(target.shape) not in self._cache_shapes:
            self._cache_shapes.add(tuple(target.shape))
            self.cache_saved = self.compile_cache.save()
        return out

    def example_inputs(self, *, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """Random images of the profile's batch and size (not zeros: those can run faster)."""
        g = torch.Generator().manual_seed(seed)
        shape = (self.profile.batch, 3, self.profile.height, self.profile.width)
        return torch.rand(shape, generator=g).to(self.device), torch.rand(shape, generator=g).to(self.device)


#: compiled entries one function (the forward, or a region) may hold across every engine of a
#: process before the engine's call fails (see the module docstring; dynamo's default is 8)
RECOMPILE_LIMIT = 64


def reset_compiled() -> None:
    """Forget every compiled function of this process (``torch._dynamo.reset()``). ``tune``
    and ``profile`` call it when they are done with a compiled engine, so their trials and
    rows do not add up to :data:`RECOMPILE_LIMIT`, and each compiled row's first call is a
    compile. An engine still in use recompiles at its next call."""
    torch._dynamo.reset()


class RecompileLimitError(RuntimeError):
    """A compiled engine's function reached :data:`RECOMPILE_LIMIT` compiled entries; dynamo
    would have run it eagerly from here on."""


def _limit_hit_types() -> tuple[type, ...]:
    """dynamo's exception for a hit recompile limit (its name has changed across releases)."""
    import torch._dynamo.exc as dexc

    found = (getattr(dexc, n, None) for n in ("FailOnRecompileLimitHit", "FailOnCacheLimitHit"))
    return tuple(t for t in found if isinstance(t, type))


@functools.cache
def _recompile_limit_names() -> tuple[str, str]:
    """dynamo's names for the recompile limit and for failing at it, as the running torch has
    them: those since torch 2.6, the old ones before (the device machine runs another release)."""
    import torch._dynamo.config as dynamo_config

    limit = "recompile_limit" if hasattr(dynamo_config, "recompile_limit") else "cache_size_limit"
    fail = "fail_on_recompile_limit_hit" if hasattr(dynamo_config, "fail_on_recompile_limit_hit") \
        else "fail_on_cache_limit_hit"
    return limit, fail


def _compile_config(*, freezing: bool) -> contextlib.ExitStack:
    """The compiler settings of a compiled engine's calls, restored after: dynamo's
    recompile limit at :data:`RECOMPILE_LIMIT` with a hard failure past it, and inductor's
    global ``freezing`` flag when ``freezing`` (it must be on when dynamo traces)."""
    import torch._dynamo.config as dynamo_config
    import torch._inductor.config as inductor_config

    stack = contextlib.ExitStack()
    limit, fail = _recompile_limit_names()
    stack.enter_context(dynamo_config.patch({limit: RECOMPILE_LIMIT, fail: True}))
    if freezing:
        stack.enter_context(inductor_config.patch(freezing=True))
    return stack


@contextlib.contextmanager
def _cudnn_benchmark(on: bool):
    """``torch.backends.cudnn.benchmark = on`` inside the block, restored after. Only that flag:
    ``cudnn.flags(...)`` would reset every cuDNN setting it is not given (benchmark_limit,
    fp32_precision, ...) and reading ``cudnn.allow_tf32`` to pass it on raises once the new
    ``fp32_precision`` API has been used."""
    saved = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = on
    try:
        yield
    finally:
        torch.backends.cudnn.benchmark = saved


def map_tensors(fn, out):
    """``out`` (a tensor, or dicts / lists / tuples of them) with ``fn`` applied to every tensor,
    the containers rebuilt as they were; anything else is kept as it is."""
    if isinstance(out, torch.Tensor):
        return fn(out)
    if isinstance(out, dict):
        return {k: map_tensors(fn, v) for k, v in out.items()}
    if isinstance(out, (list, tuple)):
        return type(out)(map_tensors(fn, v) for v in out)
    return out


def _clone(out):
    return map_tensors(torch.Tensor.clone, out)
