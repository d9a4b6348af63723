"""Does the CPU emulation of CUDA's autocast policy give the dtypes CUDA really gives?

    python benchmarks/autocast_parity.py --out parity.json            # on the GPU machine
    python benchmarks/autocast_parity.py --cpu-only --out parity.json  # the CPU half alone

Records the dtype of every module's tensor outputs over one forward (and one backward:
the dtype of every parameter gradient) of a small TwInS model, once on CUDA under real
``torch.autocast("cuda")`` and once on the CPU under
``twins_rt._amp_emulation.emulate_cuda_autocast`` with CPU autocast, and lists where they
differ. The autocast dtype itself is written as ``"low"`` so that float16 on CUDA compares
with bfloat16 on the CPU. Exit 1 on any difference (or a failed run).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import twins_rt
from twins_rt._amp_emulation import emulate_cuda_autocast

SMALL = dict(pixel_decoder_layers=1, decoder_layers=2, decoder_dim=64, num_queries=6, decoder_heads=4,
             pixel_decoder_ffn=128, decoder_ffn=128, uncertainty_k=3, hidden_dim=32, uncertainty_hidden=16)


def _name(dtype: torch.dtype, low: torch.dtype) -> str:
    return "low" if dtype == low else str(dtype).removeprefix("torch.")


def trace(*, device: str, low: torch.dtype, geometry: str, corr_impl: str, backend: str | None) -> dict:
    torch.manual_seed(0)
    model = twins_rt.create_model("atto", geometry=geometry, parsing="semantic", num_classes=4, backend=backend,
                                  corr_impl=corr_impl, **SMALL).to(device).train()
    record: list[tuple[str, list[str]]] = []

    def hook(name):
        def fn(module, args, out):
            flat = out if isinstance(out, (list, tuple)) else [out]
            record.append((name, [_name(t.dtype, low) for t in flat if isinstance(t, torch.Tensor)]))
        return fn

    for name, module in model.named_modules():
        if name:
            module.register_forward_hook(hook(name))
    g = torch.Generator().manual_seed(1)
    t, s = (torch.rand(1, 3, 64, 96, generator=g).to(device) for _ in range(2))
    with torch.autocast(device, dtype=low):
        out = model(t, s, iters=3)
    loss = sum(p.float().mean() for p in out["geometry"]) + out["uncertainty"].float().mean() \
        + out["pred_masks"].float().mean() + out["pred_logits"].float().mean()
    loss.backward()
    grads = {n: _name(p.grad.dtype, low) for n, p in model.named_parameters() if p.grad is not None}
    return {"modules": record, "grads": grads}


def compare(a: dict, b: dict) -> list[str]:
    diffs = []
    if len(a["modules"]) != len(b["modules"]):
        diffs.append(f"module calls: {len(a['modules'])} vs {len(b['modules'])}")
    for (na, da), (nb, db) in zip(a["modules"], b["modules"]):
        if na != nb or da != db:
            diffs.append(f"{na} -> {da}  vs  {nb} -> {db}")
    for n in sorted(set(a["grads"]) | set(b["grads"])):
        if a["grads"].get(n) != b["grads"].get(n):
            diffs.append(f"grad {n}: {a['grads'].get(n)} vs {b['grads'].get(n)}")
    return diffs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--cpu-only", action="store_true", help="only the emulated CPU traces (no CUDA run)")
    a = p.parse_args(argv)
    rows, failed = [], False
    for geometry, corr_impl in (("stereo", "volume"), ("stereo", "fused"), ("flow", "fused")):
        cases = [("cpu-emulated", "cpu", torch.bfloat16)]
        if not a.cpu_only:
            cases += [("cuda-float16", "cuda", torch.float16), ("cuda-bfloat16", "cuda", torch.bfloat16)]
        traces = {}
        for label, device, low in cases:
            try:
                if device == "cpu":
                    with emulate_cuda_autocast():
                        traces[label] = trace(device=device, low=low, geometry=geometry, corr_impl=corr_impl,
                                              backend="torch")
                else:
                    traces[label] = trace(device=device, low=low, geometry=geometry, corr_impl=corr_impl,
                                          backend=None)
            except Exception as exc:  # noqa: BLE001  (a failed run is a result: report it, go on)
                rows.append({"geometry": geometry, "corr_impl": corr_impl, "run": label,
                             "error": f"{type(exc).__name__}: {exc}"})
                failed = True
        ref = traces.get("cpu-emulated")
        for label, tr in traces.items():
            if label == "cpu-emulated" or ref is None:
                continue
            diffs = compare(ref, tr)
            failed |= bool(diffs)
            rows.append({"geometry": geometry, "corr_impl": corr_impl, "run": label, "module_calls": len(tr["modules"]),
                         "grads": len(tr["grads"]), "differences": diffs[:50], "n_differences": len(diffs)})
        if ref is not None:
            rows.append({"geometry": geometry, "corr_impl": corr_impl, "run": "cpu-emulated",
                         "module_calls": len(ref["modules"]), "grads": len(ref["grads"]),
                         "float32_outputs": sum("float32" in d for _, d in ref["modules"])})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"torch": torch.__version__, "device": torch.cuda.get_device_name()
                                 if torch.cuda.is_available() else "cpu", "rows": rows}, indent=1))
    for r in rows:
        print({k: v for k, v in r.items() if k != "differences"})
        for d in r.get("differences", [])[:10]:
            print("   ", d)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
