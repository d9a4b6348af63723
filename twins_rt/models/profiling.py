"""Latency / FPS / parameter profiling of TwInS backbones (library side of ``twins-rt profile``).

Timing: ``warmup`` untimed forwards, then ``repeats`` timed forwards under
``torch.inference_mode()``; on CUDA each forward is bracketed by CUDA events and the
device is synchronised before reading them (so asynchronous launches are counted), on the
CPU ``time.perf_counter``. Reported: median and p90 latency (ms) and FPS = 1000 * batch /
median. Precision ``fp16`` / ``bf16`` runs the forward under ``torch.autocast`` (weights
stay fp32, as in mixed-precision inference); the correlation stays fp32 unless the model
was built with ``corr_fp32=False``. Inputs are random images; the model has random
weights (latency does not depend on them).
"""

from __future__ import annotations

import json
import logging
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from twins_rt.models import PAPER_FPS, PAPER_PARAMS_M, count_parameters, create_model

log = logging.getLogger("twins_rt.profile")

PRECISIONS = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}


@dataclass
class ProfileResult:
    backbone: str
    params_m: float
    paper_params_m: float | None
    paper_fps: float | None
    latency_ms_median: float
    latency_ms_p90: float
    fps: float
    height: int
    width: int
    batch: int
    iters: int
    precision: str
    backend: str
    device: str
    geometry: str
    parsing: str
    latencies_ms: list[float] = field(default_factory=list)


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    pos = (len(s) - 1) * q
    lo, hi = int(pos), min(int(pos) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    import platform

    return f"cpu: {platform.processor() or platform.machine()} ({torch.get_num_threads()} threads)"


def profile_backbone(backbone: str, *, height: int = 320, width: int = 640, iters: int = 12, precision: str = "fp32",
                     batch: int = 1, backend: str | None = None, device: str = "cuda", warmup: int = 10,
                     repeats: int = 50, geometry: str = "stereo", parsing: str = "semantic", num_classes: int = 19,
                     model_options: dict | None = None) -> ProfileResult:
    """Time one backbone's full forward (returns a :class:`ProfileResult`)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but torch.cuda.is_available() is False; pass device='cpu'")
    if dev.type == "cpu" and precision == "fp16":
        raise ValueError("fp16 autocast is a CUDA setting; use precision 'bf16' or 'fp32' on the CPU")
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got {repeats} and {warmup}")
    opts = dict(model_options or {})
    opts.setdefault("uncertainty_k", iters)
    model = create_model(backbone, geometry=geometry, parsing=parsing, num_classes=num_classes, backend=backend,
                         **opts).to(dev).eval()
    params = count_parameters(model)
    gen = torch.Generator(device="cpu").manual_seed(0)
    target = torch.rand(batch, 3, height, width, generator=gen).to(dev)
    source = torch.rand(batch, 3, height, width, generator=gen).to(dev)
    dtype = PRECISIONS[precision]

    def step() -> None:
        with torch.autocast(device_type=dev.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            model(target, source, iters=iters)

    lat: list[float] = []
    with torch.inference_mode():
        for _ in range(warmup):
            step()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
            for _ in range(repeats):
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                step()
                end.record()
                torch.cuda.synchronize(dev)
                lat.append(start.elapsed_time(end))
        else:
            for _ in range(repeats):
                t0 = time.perf_counter()
                step()
                lat.append((time.perf_counter() - t0) * 1e3)
    med = statistics.median(lat)
    result = ProfileResult(
        backbone=backbone, params_m=params / 1e6, paper_params_m=PAPER_PARAMS_M.get(backbone),
        paper_fps=PAPER_FPS.get(backbone), latency_ms_median=med, latency_ms_p90=_percentile(lat, 0.9),
        fps=1000.0 * batch / med, height=height, width=width, batch=batch, iters=iters, precision=precision,
        backend=backend or "auto", device=device_name(dev), geometry=geometry, parsing=parsing, latencies_ms=lat)
    del model
    if dev.type == "cuda":
        torch.cuda.empty_cache()
    return result


def markdown_table(results: list[ProfileResult]) -> str:
    if not results:
        return "(no results)\n"
    r0 = results[0]
    head = (f"TwInS forward, {r0.width}x{r0.height}, batch {r0.batch}, {r0.iters} iterations, {r0.precision}, "
            f"backend {r0.backend}, {r0.geometry} + {r0.parsing}, on {r0.device}\n\n")
    rows = ["| backbone | params (M) | paper params (M) | median (ms) | p90 (ms) | FPS | paper FPS (RTX 4090) |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        pp = f"{r.paper_params_m:.2f}" if r.paper_params_m is not None else "-"
        pf = f"{r.paper_fps}" if r.paper_fps is not None else "-"
        rows.append(f"| {r.backbone} | {r.params_m:.2f} | {pp} | {r.latency_ms_median:.2f} | {r.latency_ms_p90:.2f} "
                    f"| {r.fps:.1f} | {pf} |")
    return head + "\n".join(rows) + "\n"


def plot(results: list[ProfileResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    names = [r.backbone for r in results]
    ax.bar(names, [r.fps for r in results], color="tab:blue", label="measured FPS")
    paper = [(n, r.paper_fps) for n, r in zip(names, results) if r.paper_fps is not None]
    if paper:
        ax.plot([n for n, _ in paper], [f for _, f in paper], "o--", color="tab:red", label="paper FPS (RTX 4090)")
    r0 = results[0]
    ax.set_ylabel("frames / s")
    ax.set_title(f"TwInS {r0.width}x{r0.height}, {r0.iters} it, {r0.precision}, {r0.backend}\n{r0.device}", fontsize=9)
    for i, r in enumerate(results):
        ax.annotate(f"{r.params_m:.1f} M", (i, r.fps), ha="center", va="bottom", fontsize=8)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def profile(backbones: list[str], *, height: int = 320, width: int = 640, iters: int = 12, precision: str = "fp32",
            batch: int = 1, backend: str | None = None, device: str = "cuda", warmup: int = 10, repeats: int = 50,
            geometry: str = "stereo", parsing: str = "semantic", num_classes: int = 19,
            out_dir: str | Path | None = None, model_options: dict | None = None) -> list[ProfileResult]:
    """Profile each backbone; with ``out_dir`` write ``profile.json``, ``profile.md`` and ``profile.png``."""
    results = []
    for name in backbones:
        r = profile_backbone(name, height=height, width=width, iters=iters, precision=precision, batch=batch,
                             backend=backend, device=device, warmup=warmup, repeats=repeats, geometry=geometry,
                             parsing=parsing, num_classes=num_classes, model_options=model_options)
        log.info("%s: %.2f M params, median %.2f ms, p90 %.2f ms, %.1f FPS", name, r.params_m,
                 r.latency_ms_median, r.latency_ms_p90, r.fps)
        results.append(r)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "profile.json").write_text(json.dumps([asdict(r) for r in results], indent=2))
        (out / "profile.md").write_text(markdown_table(results))
        plot(results, out / "profile.png")
    return results
