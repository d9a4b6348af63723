"""Which pieces survive CUDA-graph capture: every op x backend alone, then whole profiles.

    python benchmarks/capture_probe.py --out probe.json [--profiles profiles/tiny-640x320.toml ...]

Ops: each case of the correctness matrix (``twins_rt.verify.cases()``) is run eagerly on
inputs A, then captured on a side stream (``torch.cuda.graph`` + Warp's external capture),
then the static inputs are overwritten with inputs B and the graph replayed; the replay
must equal an eager call on B (max abs difference printed; the same kernels run, so it
should be 0). Profiles: the engine with ``cuda_graph`` on against the same engine's eager
forward on the same inputs. Every failure prints the exception and the last frames of its
traceback, so the first error inside a failed capture is visible. Exit code 1 if anything
failed. CUDA only.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

import torch

from twins_rt import ops, verify
from twins_rt.deploy import InferenceEngine, load_profile
from twins_rt.deploy.capture import capture_graph


def _short(exc: BaseException) -> str:
    frames = traceback.format_exception(exc)
    return "".join(frames[-6:])[-2500:]


def probe_case(case: verify.Case, backend: str, dtype: torch.dtype, device: torch.device) -> dict:
    a = case.build(torch.Generator().manual_seed(1), device, dtype)
    b = case.build(torch.Generator().manual_seed(2), device, dtype)
    static = {n: t.clone() for n, t in a.items()}
    with torch.inference_mode():
        cap = capture_graph(lambda: case.call(static, backend), device=device, warmup=1,
                            what=f"{case.op} {case.id} on {backend}")
        expected = case.call(b, backend).clone()  # eager, after the warm-up on the capture stream
        for n, t in b.items():
            static[n].copy_(t)
        out = cap.replay()
        torch.cuda.synchronize(device)
    diff = (out.double() - expected.double()).abs().max().item() if out.numel() else 0.0
    return {"max_abs_diff": diff, "passed": diff == 0.0}


def probe_profile(path: Path) -> dict:
    prof = load_profile(path).replace(cuda_graph=True)
    engine = InferenceEngine(prof)
    t, s = engine.example_inputs(seed=3)
    out = engine(t, s, clone=True)
    out2 = engine(t * 0.5 + 0.25, s, clone=True)  # replay with other inputs: not stale buffers
    eager = engine.eager(t, s)
    key = "geometry"
    diff = (out[key][-1].float() - eager[key][-1].float()).abs().max().item()
    changed = (out2[key][-1].float() - out[key][-1].float()).abs().max().item()
    torch.cuda.synchronize()
    # same kernels on the same inputs: a difference flags stale or aliased static buffers
    return {"profile": prof.name, "output": key, "max_abs_diff_vs_eager": diff,
            "changed_with_inputs": changed, "passed": diff <= 1e-2 and changed > 0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--profiles", type=Path, nargs="*", default=[])
    p.add_argument("--backends", default="warp,torch")
    p.add_argument("--dtypes", default="float32,float16")
    a = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("capture_probe: needs a CUDA device", file=sys.stderr)
        return 2
    device = torch.device("cuda")
    rows: list[dict] = []

    def record(row: dict, label: str, probe) -> None:
        """Run one probe into ``row``; a failure is recorded with its traceback tail, not raised."""
        try:
            row.update(probe())
        except Exception as exc:  # noqa: BLE001  (a probe reports every failure and goes on)
            row.update(passed=False, error=_short(exc))
        shown = {k: v for k, v in row.items() if k not in ("error", "passed")}
        print(f"{'ok  ' if row['passed'] else 'FAIL'} {label}: {shown}")
        if "error" in row:
            print(row["error"])
        rows.append(row)

    seen = set()
    for case in verify.cases():
        mode = (case.op, case.id.split("-")[0])
        if mode in seen:  # one case per op and leading id field (the mode, for the correlation ops)
            continue
        seen.add(mode)
        for backend in a.backends.split(","):
            if backend == "torch" and case.op != "corr_lookup_fused":
                continue
            for dname in a.dtypes.split(","):
                record({"op": case.op, "case": case.id, "backend": backend, "dtype": dname}, f"{case.op}[{case.id}]",
                       lambda: probe_case(case, backend, getattr(torch, dname), device))
    for path in a.profiles:
        record({"profile": str(path)}, f"profile {path}", lambda: probe_profile(path))
    failed = sum(not r["passed"] for r in rows)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"device": torch.cuda.get_device_name(), "rows": rows}, indent=1))
    print(f"capture_probe: {len(rows) - failed}/{len(rows)} passed -> {a.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
