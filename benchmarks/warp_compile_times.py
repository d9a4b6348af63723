"""First-call time of every Warp op on CUDA (module build + load), float32 then float16.

Prints one line per op as soon as it finishes, so a slow build is visible while it runs.
"""

from __future__ import annotations

import sys
import time

import torch

from twins_rt import verify


def main() -> int:
    seen: set[str] = set()
    gen = torch.Generator().manual_seed(0)
    for case in verify.cases():
        if case.op in seen:
            continue
        seen.add(case.op)
        for dtype in (torch.float32, torch.float16):
            x = {n: t.requires_grad_(n in case.differentiable) for n, t in case.build(gen, torch.device("cuda"), dtype).items()}
            t0 = time.perf_counter()
            out = case.call(x, "warp")
            torch.autograd.grad(out, [x[n] for n in case.differentiable], torch.ones_like(out))
            torch.cuda.synchronize()
            print(f"{case.op:24s} {str(dtype)[6:]:8s} first fwd+bwd {time.perf_counter() - t0:7.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
