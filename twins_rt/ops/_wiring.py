"""Autograd and ``torch.library`` wiring shared by every kernel backend.

A backend's launcher module for an op exposes plain functions over torch tensors
(contiguous, detached, on one device):

``forward(*inputs, **params) -> Tensor``
    ``inputs`` are tensors (or ``None`` for an absent optional input such as a bias).
``backward(grad_out, *inputs, needs_grad, **params) -> tuple[Tensor | None, ...]``
    one gradient per input, ``None`` where an input takes none or ``needs_grad`` is False.
``unsupported(*, device, dtype, **params) -> list[str]`` (optional)
    input-specific limits, read by the registry before dispatch.
``auto_skip(**features) -> str | None`` (optional)
    a size choice: auto selection takes the next backend, for the reason returned.
``BACKWARD_USES_OUTPUT = True`` (optional module constant)
    the forward's output is saved for backward and passed as ``backward(..., output=out)``,
    so a backward that needs it (linear attention's row statistics) does not recompute it.

Every op is a ``torch.library`` custom op, ``torch.ops.twins_rt.<op>(backend, inputs,
params)``, with a fake (meta) implementation, and its backward is a second custom op,
``torch.ops.twins_rt.<op>_backward``, wired with ``register_autograd``. So
``torch.compile(fullgraph=True)`` traces a model through the Warp and OpenCL kernels (the
compiled graph holds them as opaque calls and fuses the elementwise work around them),
AOTAutograd traces the backward, and ``torch.library.opcheck`` checks the registrations
(``tests/test_custom_ops.py``). Eager calls (not under ``torch.compile``) run the same
launcher bodies through one ``autograd.Function`` (:class:`_EagerKernel`), which skips
``torch.library``'s Python dispatch layers; ``TWINS_RT_EAGER_CUSTOM_OP=1`` sends them through
the custom ops as well.

Decisions:

- One generic signature for every op: ``(str backend, Tensor[] inputs, str params)``,
  ``params`` being the op's keyword parameters as sorted JSON (``mode``, ``radius``,
  ``eps``). An absent optional input (a bias of ``None``) is left out of ``inputs`` and
  its position recorded in ``params`` under ``"_absent"``: autograd does not record a
  custom op whose ``Tensor?[]`` holds a ``None`` (torch 2.14). Backend selection stays outside the graph: the public functions pick the
  backend in Python (at trace time under ``torch.compile``) and pass its name as a
  constant.
- The backward op returns one tensor per input; an input that takes no gradient (or whose
  gradient is not needed) gets a 0-element placeholder, turned into ``None`` by the
  autograd formula. Double backward is not supported.
- Inputs are detached and made contiguous inside the ops (``wp.from_torch`` on a tensor
  that requires grad forces a device-wide sync), so strided and channels-last inputs give
  the same results as contiguous ones. Outputs never alias inputs (a backend that would
  return an input is given a copy), as custom ops require.

Every public op ends in :func:`dispatch`: it selects the backend (registry), builds the op's
:class:`KernelCall` for it and runs the backend's module on it, the same way for every
backend: a ``torch_autograd`` backend (``torch``) is called directly, a kernel backend through
:func:`apply_kernel`. The custom ops are defined for each registered
:class:`~twins_rt.ops._spec.OpSpec` (its ``fake``) when it registers, and removed when it
unregisters. A new op adds its folder (see ``docs/adding-an-op.md``); a new backend adds its
modules and its :class:`~twins_rt.ops._registry.Backend` row.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache
from types import ModuleType

import torch
from torch._library import custom_ops as _custom_ops

from twins_rt import kernel_config
from twins_rt.ops import _spec
from twins_rt.ops._registry import BACKENDS, assume_constant_result, backend_module, direct_module, select_backend

_NAMESPACE = "twins_rt"
#: the layout inductor gives the custom ops' tensor inputs (decision D-56): contiguous, as every
#: launcher makes its inputs anyway (:func:`_prep`), so a view that is contiguous in the compiled
#: graph's own layout goes in as it is (ConvNeXt's ``permute(0, 2, 3, 1)`` of a channels-last
#: convolution output, for ``depthwise_conv2d``). Inductor's default for custom ops, the strides
#: eager tracing saw, copied such a view back into NCHW order, and the launcher copied it again.
#: A torch without the tag lets inductor pass any strides (the launcher copies where it must).
INPUT_LAYOUT = getattr(torch.Tag, "needs_contiguous_strides", torch.Tag.flexible_layout)


def _prep(t: torch.Tensor | None) -> torch.Tensor | None:
    return None if t is None else t.detach().contiguous()


# Output of each op from its inputs and params alone (the fake / meta implementations): a
# view of the registered specs' ``fake``.
FAKE_OUTPUTS = _spec.table_view(lambda s: s.fake)


def _with_absent(items: Sequence, absent: Sequence[int], fill=None) -> list:
    """The launcher's positional inputs: ``items`` (the present inputs, or one flag per present
    input) with ``fill`` re-inserted at ``absent`` (ascending, as :func:`apply_kernel` records
    them)."""
    full = list(items)
    for i in absent:
        full.insert(i, fill)
    return full


def _encoded(params: dict, absent: Sequence[int]) -> str:
    """The custom ops' ``params`` string: the keyword parameters plus ``_absent`` when any."""
    if absent:
        params = {**params, "_absent": list(absent)}
    return _encode(tuple(sorted(params.items())))


def _unpack(inputs: Sequence[torch.Tensor], params: str) -> tuple[list[torch.Tensor | None], dict, list[int]]:
    """The launcher's positional inputs (``None`` re-inserted), keyword parameters, and the
    positions of the absent inputs."""
    kw = json.loads(params)
    absent = kw.pop("_absent", [])
    return _with_absent(inputs, absent), kw, absent


def _run_forward(op: str, backend: str, full: list[torch.Tensor | None], kw: dict) -> torch.Tensor:
    """The launcher's forward on detached contiguous inputs; an output aliasing an input is copied."""
    prepared = [_prep(t) for t in full]
    out = backend_module(op, backend).forward(*prepared, **kw)
    if any(t is not None and out.data_ptr() == t.data_ptr() for t in prepared):
        out = out.clone()
    return out


def _run_backward(op: str, backend: str, grad: torch.Tensor, full: list[torch.Tensor | None], kw: dict,
                  absent: Sequence[int], needs_grad: Sequence[bool]) -> list[torch.Tensor | None]:
    """The launcher's backward: one gradient (or None) per present input, in order.

    ``full``: the inputs with ``None`` at the ``absent`` positions, and the saved forward
    output last when the launcher's ``BACKWARD_USES_OUTPUT``; ``needs_grad``: one flag per
    present input. A gradient aliasing an input or ``grad`` is copied."""
    module = backend_module(op, backend)
    if _uses_output(module):  # the saved forward output rides last in ``inputs``
        kw = {**kw, "output": full.pop().contiguous()}
    needs_full = _with_absent(needs_grad, absent, fill=False)
    prepared = [_prep(t) for t in full]
    grads = module.backward(grad.contiguous(), *prepared, needs_grad=tuple(needs_full), **kw)
    if len(grads) != len(prepared):
        raise RuntimeError(f"twins_rt.ops.{op}.{backend}.backward returned {len(grads)} gradients "
                           f"for {len(prepared)} inputs")
    out: list[torch.Tensor | None] = []
    for i, (g, need) in enumerate(zip(grads, needs_full)):
        if i in absent:
            continue
        if g is None or not need:
            out.append(None)
        elif any(x is not None and g.data_ptr() == x.data_ptr() for x in (*prepared, grad)):
            out.append(g.clone())
        else:
            out.append(g)
    return out


def _define(op: str, fake_out: Callable[..., torch.Tensor]) -> object:
    """Register ``twins_rt::<op>`` and ``twins_rt::<op>_backward`` with fake and autograd."""

    @torch.library.custom_op(f"{_NAMESPACE}::{op}", mutates_args=(), tags=(INPUT_LAYOUT,))
    def forward(backend: str, inputs: Sequence[torch.Tensor], params: str) -> torch.Tensor:
        full, kw, _ = _unpack(inputs, params)
        return _run_forward(op, backend, full, kw)

    @forward.register_fake
    def _(backend, inputs, params):
        full, kw, _ = _unpack(inputs, params)
        return fake_out(*full, **kw)

    @torch.library.custom_op(f"{_NAMESPACE}::{op}_backward", mutates_args=(), tags=(INPUT_LAYOUT,))
    def backward(backend: str, grad: torch.Tensor, inputs: Sequence[torch.Tensor],
                 needs_grad: Sequence[bool], params: str) -> list[torch.Tensor]:
        full, kw, absent = _unpack(inputs, params)
        grads = _run_backward(op, backend, grad, full, kw, absent, needs_grad)
        # no gradient: a 0-element placeholder (a custom op returns tensors)
        return [t.new_empty((0,)) if g is None else g for g, t in zip(grads, inputs)]

    @backward.register_fake
    def _(backend, grad, inputs, needs_grad, params):
        # zip stops at needs_grad: a saved output riding last in ``inputs`` takes no gradient
        return [t.new_empty(t.shape if need else (0,)) for t, need in zip(inputs, needs_grad)]

    def setup_context(ctx, inputs, output):
        backend, tensors, params = inputs
        ctx.backend, ctx.params, ctx.n_inputs = backend, params, len(tensors)
        extra = [output] if _uses_output(backend_module(op, backend)) else []
        ctx.save_for_backward(*tensors, *extra)

    def autograd_backward(ctx, grad):
        saved = list(ctx.saved_tensors)
        tensors = saved[:ctx.n_inputs]
        needs = _needs_from_ctx(ctx, [bool(t.requires_grad) for t in tensors])
        grads = backward(ctx.backend, grad, saved, needs, ctx.params)
        return None, [g if n else None for g, n in zip(grads, needs)], None

    torch.library.register_autograd(f"{_NAMESPACE}::{op}", autograd_backward, setup_context=setup_context)
    return forward


def _uses_output(module: ModuleType) -> bool:
    return bool(getattr(module, "BACKWARD_USES_OUTPUT", False))


def _needs_from_ctx(ctx, fallback: list[bool]) -> list[bool]:
    """Per-tensor ``needs_input_grad`` of the list input (position 1 of the op)."""
    flags = ctx.needs_input_grad[1] if len(ctx.needs_input_grad) > 1 else None
    if isinstance(flags, (list, tuple)) and len(flags) == len(fallback):
        return [bool(f) for f in flags]
    return fallback


def _undefine(op: str) -> None:
    """Remove ``twins_rt::<op>`` and ``twins_rt::<op>_backward`` (an unregistered spec).

    Decision: torch 2.14 has no public way to delete a custom op; this drops the library
    fragment ``torch.library.custom_op`` keeps per op (``OPDEF_TO_LIB``, what a redefinition
    replaces), its definition and ``torch.ops``' cached packet, so the name is free again."""
    for name in (op, f"{op}_backward"):
        qualname = f"{_NAMESPACE}::{name}"
        lib = _custom_ops.OPDEF_TO_LIB.pop(qualname, None)
        if lib is not None:
            lib._destroy()
        _custom_ops.OPDEFS.pop(qualname, None)
        namespace = getattr(torch.ops, _NAMESPACE)
        if name in namespace.__dict__:
            delattr(namespace, name)


def _on_spec(event: str, spec: _spec.OpSpec) -> None:
    if event == "register":
        _OPS[spec.name] = _define(spec.name, spec.fake)
    else:
        _OPS.pop(spec.name, None)
        _undefine(spec.name)


_OPS: dict[str, object] = {}
_spec.subscribe(_on_spec)


def apply_kernel(backend: str, op: str, inputs: tuple[torch.Tensor | None, ...], **params) -> torch.Tensor:
    """Run ``twins_rt.ops.<op>.<backend>`` on ``inputs`` through ``torch.ops.twins_rt.<op>``,
    autograd through the launcher's ``backward``. ``None`` inputs are optional ones left out."""
    if op not in _OPS:
        raise ValueError(f"op must be one of {sorted(_OPS)}, got {op!r}")
    if not isinstance(backend, str) or backend not in BACKENDS or BACKENDS[backend].torch_autograd:
        kernels = ", ".join(n for n, b in BACKENDS.items() if not b.torch_autograd)
        raise ValueError(f"backend must name a kernel backend ({kernels}), got {backend!r}")
    absent = [i for i, t in enumerate(inputs) if t is None]
    present = [t for t in inputs if t is not None]
    if torch.compiler.is_compiling() or _eager_via_custom_op():
        return _OPS[op](backend, present, _encoded(params, absent))
    return _EagerKernel.apply(op, backend, params, tuple(absent), *present)


def _eager_via_custom_op() -> bool:
    """``TWINS_RT_EAGER_CUSTOM_OP=1`` (or the kernel config's ``eager_custom_op``): eager calls go
    through ``torch.ops.twins_rt`` too (A/B, tests); the variable is read once per process."""
    return bool(kernel_config.get("eager_custom_op"))


class _EagerKernel(torch.autograd.Function):
    """The eager path of :func:`apply_kernel` (decision): outside ``torch.compile`` a call runs
    the same launcher bodies (:func:`_run_forward` / :func:`_run_backward`) through this one
    ``autograd.Function`` instead of ``torch.library``'s Python dispatch layers (custom op ->
    autograd kernel -> redispatch -> backend impl -> dynamo-disabled wrapper), which cost more
    host time than a small launch itself: on the 2-core CPU machine a tiny stereo fused
    lookup took 146 us per call through the custom op against 46 us in its launcher. Same
    semantics: inputs detached and contiguous, outputs never aliasing inputs, the forward
    output saved for ``BACKWARD_USES_OUTPUT`` launchers, no double backward
    (a second derivative raises)."""

    @staticmethod
    def forward(ctx, op: str, backend: str, params: dict, absent: tuple[int, ...], *tensors: torch.Tensor):
        if torch.autograd._profiler_enabled():  # a profiler's row named by op and backend
            with torch.profiler.record_function(f"twins_rt::{op}[{backend}]"):
                out = _run_forward(op, backend, _with_absent(tensors, absent), params)
        else:
            out = _run_forward(op, backend, _with_absent(tensors, absent), params)
        ctx.op, ctx.backend, ctx.params, ctx.absent = op, backend, params, absent
        extra = [out] if _uses_output(backend_module(op, backend)) else []
        ctx.save_for_backward(*tensors, *extra)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        saved = list(ctx.saved_tensors)
        needs = list(ctx.needs_input_grad[4:])
        if torch.is_grad_enabled():
            # create_graph=True: through the backward custom op, which has no autograd formula,
            # so a second derivative raises (torch's "no autograd kernel" error) instead of
            # silently being 0 (an autograd.Function's plain tensors would be)
            op_backward = getattr(torch.ops.twins_rt, f"{ctx.op}_backward")
            grads = op_backward(ctx.backend, grad, saved, needs, _encoded(ctx.params, ctx.absent))
        else:
            grads = _run_backward(ctx.op, ctx.backend, grad, _with_absent(saved, ctx.absent), ctx.params,
                                  ctx.absent, needs)
        return (None, None, None, None, *[g if n else None for g, n in zip(grads, needs)])


@assume_constant_result
def _encode(items: tuple) -> str:
    """``params`` as sorted JSON (a constant string to ``torch.compile``)."""
    return json.dumps(dict(items), sort_keys=True)


@dataclass(frozen=True)
class KernelCall:
    """What a backend runs for one op call: ``inputs`` (``None`` = an absent optional input),
    keyword ``params`` (JSON-able) and ``post``, applied to the output (e.g. unfolding heads
    that were folded into the batch)."""

    inputs: tuple[torch.Tensor | None, ...]
    params: dict = field(default_factory=dict)
    post: Callable[[torch.Tensor], torch.Tensor] | None = None


def dispatch(op: str, backend: str | None, *, device: torch.device, dtype: torch.dtype,
             features: dict[str, object], call: Callable[[str], KernelCall | torch.Tensor]) -> torch.Tensor:
    """Run one public op call on the backend the registry selects.

    Args:
        op: the op's name (a registered :class:`~twins_rt.ops._spec.OpSpec`).
        backend: the caller's ``backend=`` (a name, or ``None`` for the profile's choice /
            ``TWINS_RT_BACKEND`` / auto priority, see :func:`~twins_rt.ops._registry.select_backend`).
        device, dtype: of the op's inputs.
        features: the input facts the backends' limits and auto selection read (``mode``,
            ``radius``, sizes).
        call: builds the :class:`KernelCall` from the chosen backend's name (inputs may differ
            per backend, as ``corr_lookup_fused``'s do); it may return a tensor instead when
            nothing needs a launch (empty inputs).

    Every backend runs its module's ``forward`` on the call: a ``torch_autograd`` backend
    directly (autograd by torch), a kernel backend through :func:`apply_kernel`.
    """
    chosen = select_backend(op, backend, device, dtype, **features)
    built = call(chosen.name)
    if isinstance(built, torch.Tensor):
        return built
    if chosen.torch_autograd:
        out = direct_module(op, chosen.name).forward(*built.inputs, **built.params)
    else:
        out = apply_kernel(chosen.name, op, built.inputs, **built.params)
    return built.post(out) if built.post is not None else out
