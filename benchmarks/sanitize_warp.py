"""Drive every Warp CUDA kernel (forward and backward, float32 and float16) once, for
``compute-sanitizer --tool memcheck|racecheck python benchmarks/sanitize_warp.py``.

Each op of the correctness matrix runs on a few small shapes through ``backend="warp"``;
the sanitizer reports any out-of-bounds access or shared-memory race. The script itself
also checks the outputs are finite, so a silent failure is visible too.

Then the lookups (``corr_lookup``, ``corr_lookup_fused``, stereo and flow, forward and
backward) run on coordinates holding NaN, +-Inf, +-3e9, 1e30 and float32's +-max (issue
11: these once reached ``int(floor(x))`` unclamped and indexed out of bounds). Their
outputs are checked against the policy: NaN exactly at the non-finite pixels, 0 at the
huge ones, finite gradients (``tests/test_nonfinite.py`` is the CPU version).
"""

from __future__ import annotations

import sys

import torch

from twins_rt import ops, verify

_BAD = (float("nan"), float("inf"), float("-inf"), 3e9, -3e9, 1e30, 3.4028234e38, -3.4028234e38)


def bad_coordinates(device: torch.device, dtype: torch.dtype) -> int:
    """Every lookup kernel on NaN / Inf / huge coordinates; returns the number of failures."""
    b, c, h, w = 2, 8, 4, 16
    gen = torch.Generator().manual_seed(1)
    failures = 0
    for mode in ("stereo", "flow"):
        nc = 1 if mode == "stereo" else 2
        coords = (torch.rand((b, nc, h, w), generator=gen) * (w + 4) - 2)
        if mode == "flow":
            coords[:, 1] = torch.rand((b, h, w), generator=gen) * (h + 2) - 1
        bad = torch.zeros((b, h, w), dtype=torch.bool)
        nonfinite = torch.zeros((b, h, w), dtype=torch.bool)
        for ch in range(nc):
            for i, val in enumerate(_BAD):
                pix = (ch * len(_BAD) + i)
                bb, hh, ww = pix // (h * w), (pix // w) % h, pix % w
                coords[bb, ch, hh, ww] = val
                bad[bb, hh, ww] = True
                nonfinite[bb, hh, ww] |= not torch.isfinite(torch.tensor(val)).item()
        coords = coords.to(device)  # float32 positions (accepted with half features)
        f1 = torch.randn((b, c, h, w), generator=gen).to(device=device, dtype=dtype).requires_grad_()
        f2 = torch.randn((b, c, h, w), generator=gen).to(device=device, dtype=dtype).requires_grad_()
        levels = 2
        pyr = [v.detach().requires_grad_() for v in
               ops.corr_pyramid(ops.corr_volume(f1.detach(), f2.detach(), mode=mode, backend="torch"), levels,
                                mode=mode)]
        runs = {"corr_lookup": (lambda: ops.corr_lookup(pyr, coords, 2, mode=mode, backend="warp"), pyr),
                "corr_lookup_fused": (lambda: ops.corr_lookup_fused(f1, f2, coords, levels, 2, mode=mode,
                                                                    backend="warp"), [f1, f2])}
        for op, (fn, leaves) in runs.items():
            out = fn()
            grads = torch.autograd.grad(out, leaves, torch.randn_like(out))
            torch.cuda.synchronize()
            nan_px = out.isnan().any(1).cpu()
            ok = (torch.equal(nan_px, nonfinite) and bool(out.isnan().all(1).cpu()[nonfinite].all())
                  and bool((out.permute(0, 2, 3, 1).cpu()[bad & ~nonfinite] == 0).all())
                  and all(torch.isfinite(g).all() for g in grads))
            print(f"{op:24s} {mode + '-nonfinite-coords':36s} {str(dtype)[6:]:8s} {'ok' if ok else 'POLICY VIOLATED'}")
            failures += not ok
    return failures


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
    for dtype in (torch.float32, torch.float16):
        if bad_coordinates(device, dtype):
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
