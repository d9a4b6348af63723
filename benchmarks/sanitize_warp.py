"""Drive every Warp CUDA kernel (forward and backward, float32 and float16) once, for
``compute-sanitizer --tool memcheck|racecheck python benchmarks/sanitize_warp.py``.

Each op of the correctness matrix runs on a few small shapes through ``backend="warp"``;
the sanitizer reports any out-of-bounds access or shared-memory race. The script itself
also checks the outputs are finite, so a silent failure is visible too.

The fused stereo lookup's other kernels (:data:`STEREO_CHOICES`) run its stereo cases too, the
deformable sampling's other forward (:data:`DEFORM_CHOICES`) all of its cases, and the depthwise
convolution's ``rows`` kernels (:data:`DWCONV_CHOICES`) and the pairwise layer's other forwards
(:data:`PAIRWISE_CHOICES`) all of their cases.

Then the lookups (``corr_lookup``, ``corr_lookup_fused``, stereo and flow, forward and
backward) run on coordinates holding NaN, +-Inf, +-3e9, 1e30 and float32's +-max (these
once reached ``int(floor(x))`` unclamped and indexed out of bounds). Their
outputs are checked against the policy: NaN exactly at the non-finite pixels, 0 at the
huge ones, finite gradients (``tests/test_nonfinite.py`` is the CPU version).

Last, non-finite DATA (``bad_features``): the fused lookup with NaN / +-Inf features (an Inf
in the last column, read clamped by outside taps), the tiled pairwise layer with NaN / +-Inf
predictions (its gathered differences), the volume with features at 1e30, and the float16
linear-attention backward at N = 12800 (its float32 ``Gext``). Each is compared with the
reference run on the CPU (the device's reference runs beside it and only informs: cuDNN's
algorithms need not put NaN where the CPU's loops do): finite where it is finite (and close),
non-finite where it is
(the rule of ``tests/test_nonfinite.py``; the lookup's gradients: non-finite only where the
reference's are).
"""

from __future__ import annotations

import sys

import torch

from twins_rt import ops, verify
from twins_rt._numerics import strict_fp32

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


def _agrees(got: torch.Tensor, ref: torch.Tensor, *, loose_nonfinite: bool = False) -> bool:
    """Finite where ``ref`` is (close to it there) and non-finite where it is; with
    ``loose_nonfinite`` only "never non-finite where ``ref`` is finite"."""
    fin = torch.isfinite(ref)
    if loose_nonfinite:
        mask_ok = not bool((~torch.isfinite(got) & fin).any())
    else:
        mask_ok = torch.equal(torch.isfinite(got), fin)
    return mask_ok and torch.allclose(got[fin].float(), ref[fin].float(), rtol=2e-2, atol=2e-2)


def _disagreement(got: torch.Tensor, ref: torch.Tensor) -> str:
    """What differs: the count of finiteness mismatches and the largest difference where both
    are finite (printed beside a violation, so a GPU log says which tensor and by how much)."""
    fin = torch.isfinite(ref) & torch.isfinite(got)
    worst = (got[fin].double() - ref[fin].double()).abs().max().item() if fin.any() else 0.0
    return f"{int((torch.isfinite(got) != torch.isfinite(ref)).sum())} finiteness mismatches, max |diff| {worst:.2e}"


def bad_features(device: torch.device) -> int:
    """The non-finite data cases (float32; on CUDA also the float16 linear-attention backward);
    returns the number of failures. Each kernel is judged against the reference on the CPU
    (``both``); the reference on the device runs beside it without TF32 (``strict_fp32``)
    and only informs. A violation prints, per tensor, the finiteness mismatches and the largest
    difference."""
    with strict_fp32():
        return _bad_features(device)


def _bad_features(device: torch.device) -> int:
    gen = torch.Generator().manual_seed(2)
    b, c, h, w = 2, 8, 4, 16
    failures = 0

    def report(name: str, ok: bool, pairs: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> None:
        nonlocal failures
        print(f"{name:60s} {'ok' if ok else 'POLICY VIOLATED'}")
        for i, (g, r) in enumerate(pairs if not ok and pairs else []):
            print(f"    tensor {i} (0: output, then the gradients in argument order): {_disagreement(g, r)}")
        failures += not ok

    def both(fn_ref, fn_warp, inputs: list[torch.Tensor], fixed: tuple[torch.Tensor, ...] = ()
             ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """(truth, warp): output and input gradients of ``fn(*inputs, *fixed)``, one upstream
        gradient. The truth is the reference on the CPU in the inputs' dtype (an overflow is
        part of the policy); the reference on ``device`` runs too, and where its finiteness
        differs from the truth's the log says so (cuDNN's algorithms are not the CPU's loops)."""
        res, up = [], None
        runs = ((fn_warp, device), (fn_warp, device), (fn_ref, device), (fn_ref, device), (fn_ref, torch.device("cpu")))
        for fn, dev in runs:
            leaves = [t.detach().to(dev).clone().requires_grad_() for t in inputs]
            out = fn(*leaves, *(t.to(dev) for t in fixed))
            up = torch.randn_like(out) if up is None else up
            res.append([out, *torch.autograd.grad(out, leaves, up.to(dev, out.dtype))])
        if device.type == "cuda":
            torch.cuda.synchronize()
        got, got2, ref_dev, ref_dev2, truth = ([x.detach().cpu().double() for x in r] for r in res)
        for i in range(len(truth)):
            # run to run: a difference in finiteness is a read of memory nothing wrote, or a race
            for who, a, b in (("warp", got[i], got2[i]), (f"{device.type} reference", ref_dev[i], ref_dev2[i])):
                if not torch.equal(torch.isfinite(a), torch.isfinite(b)):
                    print(f"    note: {who} tensor {i} changed between two identical runs: {_disagreement(a, b)}")
            if not torch.equal(torch.isfinite(ref_dev[i]), torch.isfinite(truth[i])):
                print(f"    note: the {device.type} reference's tensor {i} is non-finite elsewhere than the CPU"
                      f" one: {_disagreement(ref_dev[i], truth[i])}")
        return truth, got

    for mode in ("stereo", "flow"):
        nc = 1 if mode == "stereo" else 2
        coords = torch.rand((b, nc, h, w), generator=gen) * (w - 1)
        coords[0, 0, 0] = w - 1.5  # windows off the right edge
        coords = coords.to(device)
        for what, idx, val in (("nan-f1", (0, 0, 1, 1, 2), float("nan")), ("inf-f2-edge", (1, 0, 0, 0, w - 1),
                                                                          float("inf"))):
            f = [torch.randn((b, c, h, w), generator=gen).to(device) for _ in range(2)]
            f[idx[0]][idx[1:]] = val
            ref, got = both(lambda a, z, xy: ops.REFERENCES["corr_lookup_fused"](a, z, xy, 2, 2, mode=mode),
                            lambda a, z, xy: ops.corr_lookup_fused(a, z, xy, 2, 2, mode=mode, backend="warp"), f,
                            fixed=(coords,))
            ok = _agrees(got[0], ref[0]) and all(_agrees(g, r, loose_nonfinite=True) for g, r in zip(got[1:], ref[1:]))
            report(f"corr_lookup_fused {mode} {what}", ok, list(zip(got, ref)))
        big = [torch.full((b, c, h, w), 1e30), torch.randn((b, c, h, w), generator=gen) * 1e30]
        ref, got = both(lambda a, z: ops.REFERENCES["corr_volume"](a, z, mode=mode),
                        lambda a, z: ops.corr_volume(a, z, mode=mode, backend="warp"), [t.to(device) for t in big])
        report(f"corr_volume {mode} features-at-1e30", all(_agrees(g, r) for g, r in zip(got, ref)), list(zip(got, ref)))
    for nk, d in ((3, 1), (5, 2), (22, 1)):
        p = nk * (nk - 1) // 2 * d
        for val in (float("nan"), float("inf"), float("-inf")):
            preds = torch.randn((nk, b, d, h, w), generator=gen)
            preds[1, 0, d - 1, 1, 2] = val
            args = [preds.to(device), torch.randn((64, p), generator=gen).to(device),
                    torch.randn((64,), generator=gen).to(device)]
            ref, got = both(ops.REFERENCES["pairwise_sqdiff_linear"],
                            lambda *a: ops.pairwise_sqdiff_linear(*a, backend="warp"), args)
            report(f"pairwise_sqdiff_linear K{nk} D{d} pred={val}", all(_agrees(g, r) for g, r in zip(got, ref)),
                   list(zip(got, ref)))
    if device.type != "cuda":  # Warp's CPU backend has no float16 linear attention
        return failures
    q, k, v = (torch.randn((1, 12800, 32), generator=gen).mul(0.5).to(device).half() for _ in range(3))
    ref, got = both(lambda *a: ops.REFERENCES["linear_attention"](*(t.double() for t in a)).half(),
                    lambda *a: ops.linear_attention(*a, backend="warp"), [q, k, v])
    rel = [((g.double() - r.double()).norm() / r.double().norm()).item() for g, r in zip(got[1:], ref[1:])]
    report(f"linear_attention float16 backward N=12800 rel.err {max(rel):.1e}", max(rel) < 5e-3)
    return failures


#: the stereo lookup's other kernel pairs (``stereo_forward``, ``stereo_backward``), driven on the
#: op's stereo cases beside the defaults
STEREO_CHOICES = (("rows", "strips"), ("gather", "gather"), ("gather", "strips"), ("taps", "levels"), ("window", "levels"),
                  ("gather", "chunks"), ("gather", "matrix"), ("pooled", "rows"))
#: the deformable sampling's other forward kernels (``deform_forward``), on all of its cases
DEFORM_CHOICES = ("channels", "lanes", "split", "split4", "split4x4")
#: linear attention's other forward and backward (``attention_forward``, ``_backward``), on all of its cases
ATTENTION_CHOICES = (("simt", "tile"), ("tile", "simt"), ("vec", "vec"))
#: the depthwise convolution's ``rows`` kernels, each at every size
DWCONV_CHOICES = ("rows4", "rows2")
#: the pairwise layer's other forward kernels (``pairwise_forward``), on all of its cases
PAIRWISE_CHOICES = ("px4",)


def _drive(case, gen: torch.Generator, device: torch.device, label: str = "") -> bool:
    """One case forward and backward in float32 and float16; False at a non-finite result."""
    for dtype in (torch.float32, torch.float16):
        inputs = case.build(gen, device, dtype)
        leaves = {n: t.detach().requires_grad_(n in case.differentiable) for n, t in inputs.items()}
        out = case.call(leaves, "warp")
        grads = torch.autograd.grad(out, [leaves[n] for n in case.differentiable], torch.randn_like(out))
        torch.cuda.synchronize()
        ok = torch.isfinite(out).all() and all(torch.isfinite(g).all() for g in grads)
        print(f"{case.op:24s} {case.id + label:36s} {str(dtype)[6:]:8s} {'ok' if ok else 'NON-FINITE'}")
        if not ok:
            return False
    return True


def _other_kernels() -> list[tuple[str, str, list[dict[str, str]]]]:
    """(op, case id prefix, the kernel switches of each run) of the kernels the defaults do not
    reach: each op's cases whose id starts with the prefix, again under each run's switches."""
    return [("corr_lookup_fused", "stereo", [dict(stereo_forward=f, stereo_backward=b) for f, b in STEREO_CHOICES]),
            ("ms_deform_attn", "", [dict(deform_forward=f) for f in DEFORM_CHOICES]),
            ("linear_attention", "", [dict(attention_forward=f, attention_backward=b) for f, b in ATTENTION_CHOICES]),
            ("depthwise_conv2d", "", [dict(dwconv_forward=f) for f in DWCONV_CHOICES]),
            ("pairwise_sqdiff_linear", "", [dict(pairwise_forward=f) for f in PAIRWISE_CHOICES])]


def main() -> int:
    from twins_rt.kernel_config import kernel_config

    device = torch.device("cuda")
    gen = torch.Generator().manual_seed(0)
    for case in verify.cases()[::2]:  # ordered by op, >= 2 cases each: every op is covered
        if not _drive(case, gen, device):
            return 1
    for op, prefix, runs in _other_kernels():
        cases = [c for c in verify.cases() if c.op == op and c.id.startswith(prefix)]
        for switches in runs:
            label = " " + "/".join(switches.values())
            with kernel_config(**switches):
                if not all(_drive(case, gen, device, label) for case in cases):
                    return 1
    for dtype in (torch.float32, torch.float16):
        if bad_coordinates(device, dtype):
            return 1
    return 1 if bad_features(device) else 0


if __name__ == "__main__":
    sys.exit(main())
