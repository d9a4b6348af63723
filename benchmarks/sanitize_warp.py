"""Drive every Warp CUDA kernel (forward and backward, float32 and float16) once, for
``compute-sanitizer --tool memcheck|racecheck python benchmarks/sanitize_warp.py``.

Each op of the correctness matrix runs on a few small shapes through ``backend="warp"``;
the sanitizer reports any out-of-bounds access or shared-memory race. The script itself
also checks the outputs are finite, so a silent failure is visible too.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from twins_rt import verify  # noqa: E402


def main() -> int:
    device = torch.device("cuda")
    gen = torch.Generator().manual_seed(0)
    for case in verify.cases()[::2]:  # ordered by op, >= 2 cases each: every op is covered
        for dtype in (torch.float32, torch.float16):
            inputs = case.build(gen, device, dtype)
            leaves = {n: t.detach().requires_grad_(n in case.differentiable) for n, t in inputs.items()}
            out = case.call(leaves, "warp")
            grads = torch.autograd.grad(out, [leaves[n] for n in case.differentiable], torch.randn_like(out))
            torch.cuda.synchronize()
            ok = torch.isfinite(out).all() and all(torch.isfinite(g).all() for g in grads)
            print(f"{case.op:24s} {case.id:36s} {str(dtype)[6:]:8s} {'ok' if ok else 'NON-FINITE'}")
            if not ok:
                return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
