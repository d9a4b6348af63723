"""The model's channel for backend choices: a per-op table on every module that calls an op.

``TwinsModel.set_backend(name)`` (the spec's one backend for every op) and
``TwinsModel.set_op_backends({op: name})`` (a deployment profile's ``[backends]`` table,
set by the engine) both write the same table into every :class:`OpsModule`; each op call
passes ``backend=self.backend_for(op)``. So the model's choice reaches dispatch as the op's
``backend=`` argument, strict (a named backend that cannot run raises ``BackendError``), and
is a plain attribute that ``torch.compile`` reads as a constant. Ops without an entry get
``None``: ``TWINS_RT_BACKEND`` / ``twins_rt.ops.op_backends`` / auto priority, as for any
direct op call.
"""

from __future__ import annotations

from collections.abc import Mapping


class OpsModule:
    """Mixin: ``backends`` maps op names to backend names (absent = auto)."""

    backends: Mapping[str, str] = {}

    def backend_for(self, op: str) -> str | None:
        return self.backends.get(op)
