"""Op specs: every fact the runtime keeps about one op, registered by the op's own folder.

Each ``twins_rt/ops/<op>/__init__.py`` ends with one ``register(OpSpec(...))``. The central
tables (``_registry.OPS`` and ``_AUTO_PRIORITY``, ``_wiring.FAKE_OUTPUTS``, ``ops.REFERENCES``,
``verify.cases()``, ``deploy.tune.OPS_IN_MODEL``) are live views of the registered specs, so a
new op is its folder plus its kernel files (``docs/adding-an-op.md``).

Decisions:

- The import arrow runs from each op folder to this module, never back: this module imports
  nothing from ``twins_rt.ops``. Modules that derive state from the specs (the custom ops of
  ``_wiring``, the launcher-module cache of ``_registry``) :func:`subscribe` to registrations
  instead of being imported here.
- Views are computed from the registry on access and cached until the next (un)registration,
  so a name imported once (``from twins_rt.ops import OPS``) stays current.
- Registration order is the order of every view (the check table, ``OPS``): ``twins_rt.ops``
  imports the contract's ops in the contract's order.
- Benchmark cases (:class:`BenchCase`) live in the specs too, and every benchmark script
  (``bench_ops.py``, ``op_memory.py``, ``ncu_ops.py``, ``targets.py``) reads them through
  :func:`bench_cases`: one case table, so a shape or name changes in one place and a new op's
  cases reach every benchmark. Each script keeps its own timing or measuring logic.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import torch

# Sizes of verify cases: "test" is the suite's and ``twins-rt check``'s table, "gradcheck" the
# tiny float64 shapes of gradcheck and opcheck.
CASE_SIZES = ("test", "gradcheck")


@dataclass(frozen=True)
class Case:
    """One op call on one shape: ``build(gen, device, dtype)`` -> inputs, ``call(inputs, backend)``."""

    op: str
    id: str
    build: Callable[[torch.Generator, torch.device, torch.dtype], dict[str, torch.Tensor]]
    call: Callable[[dict[str, torch.Tensor], str | None], torch.Tensor]
    differentiable: tuple[str, ...]
    reference: Callable[[dict[str, torch.Tensor]], torch.Tensor]


# The benchmark scripts that read :func:`bench_cases`: ``ops`` = bench_ops.py (and targets.py,
# which reads its results), ``memory`` = op_memory.py, ``ncu`` = ncu_ops.py.
BENCHMARKS = ("ops", "memory", "ncu")


@dataclass(frozen=True)
class BenchInputs:
    """One benchmark call's inputs: ``function(*args, **kwargs, backend=b)`` or
    ``reference(*args, **kwargs)``; the tensor arguments that require grad are its leaves."""

    args: tuple[object, ...]
    kwargs: Mapping[str, object] = field(default_factory=dict)

    @property
    def leaves(self) -> tuple[torch.Tensor, ...]:
        return tuple(a for a in self.args if isinstance(a, torch.Tensor) and a.requires_grad)


@dataclass(frozen=True)
class BenchCase:
    """One benchmark shape of an op, shared by every benchmark script.

    Attributes:
        op: the op it calls (the spec's name).
        name: the stable case name (``bench_ops``' and ``targets``' case column).
        params: the shape parameters, passed to ``make`` as keywords.
        make: ``make(*, device, dtype, generator, **params) -> BenchInputs``; draws its inputs
            through ``twins_rt.ops._cases``.
        dtype: the inputs' dtype.
        quick: in ``bench_ops.py --quick`` runs.
        bytes_min / flops: the least bytes moved and the arithmetic of one forward (``None``:
            not given); ``bench_ops`` turns them into achieved rates.
        notes: further numbers recorded with the case's rows (``bench_ops``' ``extra``).
        benchmarks: the scripts of :data:`BENCHMARKS` that run it (default: all of them).
        labels: benchmark -> the name it lists the case under where that is not the default
            (``ncu``: ``<op>-<name>``; ``memory``: ``<op>``, the key of its memory target).
        memory_target: the bound on the forward peak / the reference's forward peak
            (``op_memory``'s target column); ``None``: no target.
        small: the shrunken case ``op_memory.py --small`` runs in its place (tests); ``None``:
            the case itself.
        beside: the name of a case (of the same bench_ops group) whose rows this case's rows
            follow, so a volume is listed beside the lookup of its shape.
    """

    op: str
    name: str
    params: Mapping[str, object]
    make: Callable[..., BenchInputs]
    dtype: torch.dtype = torch.float32
    quick: bool = False
    bytes_min: float | None = None
    flops: float | None = None
    notes: Mapping[str, float] = field(default_factory=dict)
    benchmarks: frozenset[str] = frozenset(BENCHMARKS)
    labels: Mapping[str, str] = field(default_factory=dict)
    memory_target: float | None = None
    small: BenchCase | None = None
    beside: str | None = None

    def build(self, device: str | torch.device, *, dtype: torch.dtype | None = None,
              generator: torch.Generator | None = None) -> BenchInputs:
        """The case's inputs on ``device`` (in ``dtype``, by default the case's own)."""
        return self.make(device=torch.device(device), dtype=self.dtype if dtype is None else dtype,
                         generator=generator, **self.params)

    def label(self, benchmark: str) -> str:
        """The name ``benchmark`` lists this case under."""
        if benchmark not in BENCHMARKS:
            raise ValueError(f"benchmark must be one of {BENCHMARKS}, got {benchmark!r}")
        default = {"ops": self.name, "memory": self.op, "ncu": f"{self.op}-{self.name}"}[benchmark]
        return self.labels.get(benchmark, default)


@dataclass(frozen=True)
class OpSpec:
    """Everything about one op that lives outside its backends' launcher modules.

    Attributes:
        name: the op's name: ``torch.ops.twins_rt.<name>``, keys of every table.
        package: the module path of the op's folder; backend ``b`` runs ``<package>.<b>``
            (``torch.py``, ``warp.py``, ``opencl.py``): a backend implements the op when that
            module exists.
        function: the public function (validates, then ``_wiring.dispatch``).
        reference: the pure-PyTorch ground truth with the public signature.
        fake: the output of a kernel launch from the launcher's inputs and params alone, the
            ``register_fake`` of ``torch.ops.twins_rt.<name>``. With the launchers'
            ``backward`` (and ``BACKWARD_USES_OUTPUT``) it is all the autograd wiring needs:
            ``_wiring`` defines the forward and backward custom ops from it at registration.
        cases: verify cases per size in :data:`CASE_SIZES` (a builder each, called per query).
        auto_priority: device type -> backends in the order auto selection tries them; a device
            absent here gets ``("torch",)``. From measurements: cite them where the spec is made.
        verify_torch: the torch backend computes something other than the reference on the
            verify cases, so the correctness matrix checks it too.
        tune_rank: position of the op's ``backends.<op>`` knob in ``twins-rt tune``'s search
            (lower first); ``None`` when the model never calls the op.
        bench_cases: the op's benchmark shapes (:class:`BenchCase`), in the order the
            benchmarks list them; read through :func:`bench_cases`.
    """

    name: str
    package: str
    function: Callable[..., torch.Tensor]
    reference: Callable[..., torch.Tensor]
    fake: Callable[..., torch.Tensor]
    cases: Mapping[str, Callable[[], list[Case]]]
    auto_priority: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    verify_torch: bool = False
    tune_rank: int | None = None
    bench_cases: tuple[BenchCase, ...] = ()

    def backend_module(self, backend: str) -> str:
        """The module path of ``backend``'s implementation of this op."""
        return f"{self.package}.{backend}"


_SPECS: dict[str, OpSpec] = {}
_LISTENERS: list[Callable[[str, OpSpec], None]] = []
_VERSION = [0]  # bumped by every (un)registration: the views' cache key


def register(spec: OpSpec) -> OpSpec:
    """Add ``spec`` to every view (and, through the listeners, define its custom ops)."""
    if not spec.name.isidentifier():
        raise ValueError(f"OpSpec.name must be a Python identifier, got {spec.name!r}")
    if spec.name in _SPECS:
        raise ValueError(f"op {spec.name!r} is already registered (by {_SPECS[spec.name].package}); "
                         "unregister it first")
    unknown = sorted(set(spec.cases) - set(CASE_SIZES))
    if unknown:
        raise ValueError(f"OpSpec({spec.name!r}).cases: unknown sizes {unknown}, expected some of {CASE_SIZES}")
    _check_bench_cases(spec)
    _SPECS[spec.name] = spec
    _VERSION[0] += 1
    try:
        for listener in _LISTENERS:
            listener("register", spec)
    except Exception:
        unregister(spec.name)  # a listener refused the spec: leave no half-registered op behind
        raise
    return spec


def _check_bench_cases(spec: OpSpec) -> None:
    """``ValueError`` unless every bench case calls ``spec``'s op under a name of its own and
    names known benchmarks."""
    names = [c.name for c in spec.bench_cases]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"OpSpec({spec.name!r}).bench_cases: repeated names {dup}")
    for case in spec.bench_cases:
        if case.op != spec.name:
            raise ValueError(f"OpSpec({spec.name!r}).bench_cases: case {case.name!r} is for op {case.op!r}")
        unknown = sorted((set(case.benchmarks) | set(case.labels)) - set(BENCHMARKS))
        if unknown:
            raise ValueError(f"OpSpec({spec.name!r}).bench_cases: case {case.name!r} names unknown benchmarks "
                             f"{unknown}, expected some of {BENCHMARKS}")


def unregister(name: str) -> OpSpec:
    """Remove op ``name`` from every view (and its custom ops); returns its spec."""
    spec = get(name)
    del _SPECS[name]
    _VERSION[0] += 1
    for listener in reversed(_LISTENERS):
        listener("unregister", spec)
    return spec


@contextlib.contextmanager
def registered(spec: OpSpec) -> Iterator[OpSpec]:
    """``spec`` registered for the block, unregistered after it (tests, experiments)."""
    register(spec)
    try:
        yield spec
    finally:
        unregister(spec.name)


def subscribe(listener: Callable[[str, OpSpec], None]) -> None:
    """Call ``listener(event, spec)`` (``event``: ``"register"`` / ``"unregister"``) on every
    change, starting with a ``"register"`` for each spec registered so far."""
    _LISTENERS.append(listener)
    for spec in list(_SPECS.values()):
        listener("register", spec)


def get(name: str) -> OpSpec:
    spec = _SPECS.get(name)
    if spec is None:
        raise ValueError(f"op must be one of {tuple(_SPECS)}, got {name!r}")
    return spec


def specs() -> tuple[OpSpec, ...]:
    """The registered specs in registration order."""
    return tuple(_SPECS.values())


def bench_cases(op: str | None = None, *, quick: bool = False,
                benchmark: str | None = None) -> tuple[BenchCase, ...]:
    """The registered ops' benchmark cases in registration order: of op ``op`` only (``None``:
    every op), only those of ``--quick`` runs (``quick``), only those ``benchmark`` runs."""
    if op is not None:
        get(op)
    if benchmark is not None and benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark must be one of {BENCHMARKS}, got {benchmark!r}")
    return tuple(c for s in specs() if op is None or s.name == op for c in s.bench_cases
                 if (c.quick or not quick) and (benchmark is None or benchmark in c.benchmarks))


def bench_case(op: str, name: str) -> BenchCase:
    """The bench case ``name`` of op ``op``; ``ValueError`` naming the known ones otherwise."""
    found = [c for c in bench_cases(op) if c.name == name]
    if not found:
        raise ValueError(f"op {op!r} has no bench case {name!r}; it has {[c.name for c in bench_cases(op)]}")
    return found[0]


T = TypeVar("T")


class _Live(Generic[T]):
    """A value computed from the registered specs, recomputed after each (un)registration."""

    def __init__(self, build: Callable[[], T]) -> None:
        self._build = build
        self._cached: tuple[int, T] | None = None

    def _value(self) -> T:
        if self._cached is None or self._cached[0] != _VERSION[0]:
            self._cached = (_VERSION[0], self._build())
        return self._cached[1]

    def __repr__(self) -> str:
        return repr(self._value())


class NameView(_Live[tuple[str, ...]], Sequence[str]):
    """A live tuple of op names: compares, hashes and prints as the tuple it currently is."""

    def __getitem__(self, index):
        return self._value()[index]

    def __len__(self) -> int:
        return len(self._value())

    def __contains__(self, name: object) -> bool:
        return name in self._value()

    def __eq__(self, other: object) -> bool:
        if isinstance(other, NameView):
            other = other._value()
        return self._value() == other

    def __hash__(self) -> int:
        return hash(self._value())


class TableView(_Live[dict], Mapping):
    """A live read-only dict (op -> fact, or device -> op -> fact)."""

    def __getitem__(self, key):
        return self._value()[key]

    def __iter__(self) -> Iterator:
        return iter(self._value())

    def __len__(self) -> int:
        return len(self._value())


def name_view(pick: Callable[[Sequence[OpSpec]], Sequence[str]] | None = None) -> NameView:
    """Names of the registered ops, all of them or ``pick(specs)``."""
    return NameView(lambda: tuple(pick(specs()) if pick else _SPECS))


def table_view(value: Callable[[OpSpec], object]) -> TableView:
    """``{op: value(spec)}`` over the registered ops."""
    return TableView(lambda: {s.name: value(s) for s in specs()})
