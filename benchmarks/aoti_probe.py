"""torch.export + AOTInductor of a deployment profile's model: whether it exports with the
runtime's custom ops, what the package costs to build, and process start -> first output of a
fresh process that loads it (the ahead-of-time alternative to the compile cache, decision D-54).

    python benchmarks/aoti_probe.py profiles/tiny-640x320-compile.toml --out aoti
    python benchmarks/aoti_probe.py PROFILE --weights W.pt --package ENGINE_AOT_FOLDER --out aoti

The second form times a package an engine built already (``infer --aot-package``, as
``first_output.py``'s ``aot-cold`` row does) instead of building another: export and
packaging are skipped, the rest is the same.

The model is the profile's engine without compile and CUDA graph (its backends, precision,
precast weights, memory format and ``[kernels]`` switches kept), wrapped so the profile's
autocast is entered inside the exported forward (an autocast entered around ``export`` is not
captured: the program would run the half-precision model's casts without it). ``iters`` is
fixed in the package, as a compiled profile fixes it. Steps, each timed:

- ``export``: ``torch.export.export``; the ``torch.ops.twins_rt`` custom ops it holds (at any
  depth of the exported program) are listed;
- ``package``: ``torch._inductor.aoti_compile_and_package``; its size;
- ``in-process``: the loaded package's outputs against the eager model's (max abs difference),
  its latency (median of plain calls) and, on CUDA, of CUDA-graph replays of it (or why the
  capture failed);
- ``fresh process``: a new interpreter imports torch and the package loader
  (``twins_rt.deploy.aot_package``, which registers the custom ops the package calls back
  into), makes its device context, loads the package as a deployment does and runs one
  forward; the parent times spawn to exit, the child reports each of those steps' seconds and
  its stderr tail (with ``AOTI_LOG_LOADING=1``: the loader's own timings where the package was
  built by a torch whose ``aoti_runtime/model_base.h`` has that macro; torch 2.11's has not,
  so a package built by it prints none).
  The package's contents by kind and size are listed too.

Writes ``aoti.json`` and ``aoti.md``; exit 1 when a step failed (the report says which and why).
The target is issue 29's: process start -> first output of at most :data:`TARGET_S` seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch import nn

from twins_rt._files import write_text_atomic
from twins_rt.deploy.aot_package import ExportedForward, load_package, package_program

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 15.0

# The fresh process: import, load, one forward on random inputs of the package's shapes; one
# JSON line on stdout. Arguments: package path, device, the inputs' shapes (JSON).
_CHILD = """
import json, sys, time
t0 = time.perf_counter()
import torch
from pathlib import Path
from twins_rt.deploy.aot_package import load_package  # registers torch.ops.twins_rt.*, which the package calls
t1 = time.perf_counter()
dev = torch.device(sys.argv[2])
if dev.type == "cuda":  # the context apart from the package's own load
    torch.empty(1, device=dev)
    torch.cuda.synchronize(dev)
t2 = time.perf_counter()
steps = {}
runner = load_package(Path(sys.argv[1]), dev, timings=steps)
t3 = time.perf_counter()
with torch.no_grad():
    out = runner(*[torch.rand(shape, device=dev) for shape in json.loads(sys.argv[3])])
if dev.type == "cuda":
    torch.cuda.synchronize(dev)
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "device_init_s": t2 - t1, "load_s": t3 - t2, "first_forward_s": t4 - t3,
                  **{f"load_{k}": v for k, v in steps.items()}}))
"""

#: the loader's own timing lines: compiled into the package from the building torch's runtime
#: headers (2.14's have them, 2.11's not), printed with this variable set
CHILD_ENV = {"AOTI_LOG_LOADING": "1"}
#: stderr lines of the fresh process kept in aoti.json
LOG_LINES = 60


def package_contents(package: Path) -> dict[str, list]:
    """What the package holds: ``{kind: [files, MiB]}`` by file suffix (``so``, ``cubin``, ``cpp``,
    ``json``, ...), so a slow load can be told apart from a big one."""
    import zipfile

    kinds: dict[str, list] = {}
    with zipfile.ZipFile(package) as z:
        for info in z.infolist():
            name = info.filename.rsplit("/", 1)[-1]
            kind = name.rsplit(".", 1)[-1] if "." in name.lstrip(".") else "other"
            entry = kinds.setdefault(kind, [0, 0.0])
            entry[0] += 1
            entry[1] += info.file_size / 2**20
    return {k: [n, round(mb, 2)] for k, (n, mb) in sorted(kinds.items())}


def custom_ops(program: torch.export.ExportedProgram) -> list[str]:
    """The ``torch.ops.twins_rt`` ops an exported program calls, in every nested graph."""
    found = set()
    for module in program.graph_module.modules():
        graph = getattr(module, "graph", None)
        for node in graph.nodes if isinstance(graph, torch.fx.Graph) else ():
            name = str(node.target)
            if name.startswith("twins_rt."):
                found.add(name)
    return sorted(found)


def time_runner(runner, inputs: tuple[torch.Tensor, ...]) -> dict:
    """The loaded package's latency: median ms of plain calls, and on CUDA of CUDA-graph
    replays (``graph_error`` instead when the capture fails: the engine's ``cuda_graph``
    profiles replay the package in a graph)."""
    from twins_rt.deploy.capture import capture_graph
    from twins_rt.deploy.timing import measure_latency

    device = inputs[0].device
    out = {"run_ms": measure_latency(lambda: runner(*inputs), device=device, warmup=2, runs=10,
                                     max_seconds=60.0).median_ms}
    if device.type == "cuda":
        try:
            cap = capture_graph(lambda: runner(*inputs), device=device, warmup=1, sync_check=True,
                                what="the AOT package's forward")
            out["graph_replay_ms"] = measure_latency(cap.graph.replay, device=device, warmup=3, runs=20,
                                                     max_seconds=60.0).median_ms
        except RuntimeError as exc:
            text = str(exc).strip()
            out["graph_error"] = f"{type(exc).__name__}: {text.splitlines()[0][:300] if text else ''}"
    return out


def max_abs_diff(a, b) -> float:
    fa, _ = torch.utils._pytree.tree_flatten(a)
    fb, _ = torch.utils._pytree.tree_flatten(b)
    if len(fa) != len(fb):
        raise ValueError(f"the package returned {len(fa)} tensors, the model {len(fb)}")
    return max(((x.float() - y.float()).abs().max().item() for x, y in zip(fa, fb)), default=0.0)


def find_package(path: Path) -> Path:
    """``path`` itself (a ``.pt2`` file) or the one package in the folder ``path`` (an engine's
    ``--aot-package`` folder; a build's hidden temporary files are not packages)."""
    if path.is_file() and path.suffix == ".pt2":
        return path
    if not path.is_dir():
        raise ValueError(f"--package {path}: neither a .pt2 file nor a folder")
    found = sorted(f for f in path.glob("*.pt2") if not f.name.startswith("."))
    if len(found) != 1:
        raise ValueError(f"--package {path}: {len(found)} packages in the folder ({', '.join(f.name for f in found) or 'none'}); "
                         "name the file")
    return found[0]


def probe(profile_path: Path, out: Path, *, device: str | None, python: str, timeout_s: float,
          weights: Path | None = None, package: Path | None = None) -> dict:
    """The report of one profile: its engine's model (no compile, no graph; ``weights`` loaded
    where given) exported, packaged and loaded by a fresh process (:func:`probe_module`), or an
    existing ``package`` of it (built with the same weights) loaded and compared."""
    from twins_rt.deploy import load_profile
    from twins_rt.deploy.engine import InferenceEngine

    prof = load_profile(profile_path)
    plain = prof.replace(compile=False, compile_freezing=False, compile_regions=False, cuda_graph=False)
    engine = InferenceEngine(plain, device=device, weights=weights)
    inputs = tuple(engine._prepare(t, n) for t, n in zip(engine.example_inputs(), ("target", "source")))
    wrapped = ExportedForward(engine.model, device_type=engine.device.type, dtype=engine.dtype, iters=prof.iters)
    report: dict = {"profile": prof.name, "device": str(engine.device), "batch": prof.batch, "size": [prof.width, prof.height],
                    "precision": prof.precision, "iters": prof.iters, "backends": dict(prof.backends),
                    "kernels": dict(prof.kernels), "target_s": TARGET_S, "torch": torch.__version__}
    if engine.device.type == "cuda":
        report["card"] = torch.cuda.get_device_name(engine.device)
    if weights is not None:
        report["weights"] = str(weights)
    given = package is not None
    report.update(probe_module(wrapped, inputs, package if given else out / f"{prof.name}.pt2", kernels=prof.kernels,
                               python=python, timeout_s=timeout_s, existing=given))
    return report


def probe_module(module: nn.Module, inputs: tuple[torch.Tensor, ...], package: Path, *, kernels: dict,
                 python: str, timeout_s: float, existing: bool = False) -> dict:
    """Export ``module(*inputs)``, package it with AOTInductor at ``package``, compare the loaded
    package's outputs with the module's, then time a fresh process that loads it and runs it on
    random inputs of the same shapes. ``existing``: ``package`` is there already (built from this
    module), so export and packaging are skipped. Returns the timings; ``failed`` / ``error``
    name the step that failed and why."""
    from twins_rt import kernel_config

    report: dict = {}
    with torch.no_grad(), kernel_config.kernel_config(**kernels):
        reference = module(*inputs)
        step = "export"
        try:
            if existing:
                built = package
                report["package_from"] = str(package)
            else:
                t0 = time.perf_counter()
                program = torch.export.export(module, inputs)
                report["export_s"] = time.perf_counter() - t0
                report["custom_ops"] = custom_ops(program)
                step = "package"
                t0 = time.perf_counter()
                built = package_program(program, package)
                report["package_s"] = time.perf_counter() - t0
            report["package_mb"] = Path(built).stat().st_size / 2**20
            report["package_contents"] = package_contents(Path(built))
            step = "in-process"
            runner = load_package(Path(built), inputs[0].device)
            report["max_abs_diff"] = max_abs_diff(runner(*inputs), reference)
            report.update(time_runner(runner, inputs))
        except Exception as exc:  # noqa: BLE001  (any failure of a torch step is the probe's finding)
            text = str(exc).strip()
            report["failed"] = step
            report["error"] = f"{type(exc).__name__}: {text.splitlines()[0][:400] if text else ''}"
            return report
    step = "fresh process"
    shapes = json.dumps([list(t.shape) for t in inputs])
    env = dict(os.environ, **CHILD_ENV,
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    t0 = time.perf_counter()
    try:
        res = subprocess.run([python, "-c", _CHILD, str(package), str(inputs[0].device), shapes], env=env,
                             capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        report["failed"], report["error"] = step, f"timed out after {timeout_s} s"
        return report
    report["fresh_wall_s"] = time.perf_counter() - t0
    if res.returncode != 0:
        report["failed"] = step
        report["error"] = (res.stderr.strip().splitlines() or ["?"])[-1][:400]
        return report
    report.update(json.loads(res.stdout.strip().splitlines()[-1]))
    report["fresh_log"] = res.stderr.strip().splitlines()[-LOG_LINES:]
    return report


def write_report(report: dict, out: Path) -> None:
    write_text_atomic(out / "aoti.json", json.dumps(report, indent=1) + "\n")
    lines = [f"torch.export + AOTInductor of `{report['profile']}` on {report.get('card', report['device'])} "
             f"(batch {report['batch']}, {report['size'][0]}x{report['size'][1]}, {report['precision']}, "
             f"{report['iters']} iterations; torch {report['torch']}). Target: process start -> first output "
             f"<= {report['target_s']:g} s.", ""]
    if "package_from" in report:
        lines += [f"The package is {report['package_from']}, built before this probe (its export and "
                  "packaging not timed here).", ""]
    if "failed" in report:
        lines += [f"**Failed at {report['failed']}:** {report['error']}", ""]
    rows = [("export", "export_s", "s"), ("package (AOTInductor compile)", "package_s", "s"),
            ("package size", "package_mb", "MiB"), ("outputs vs eager, max abs diff", "max_abs_diff", ""),
            ("a call of the loaded package (median)", "run_ms", "ms"),
            ("a CUDA-graph replay of it (median)", "graph_replay_ms", "ms"),
            ("fresh process: spawn to exit", "fresh_wall_s", "s"), ("  of which import torch + twins_rt", "import_s", "s"),
            ("  device context", "device_init_s", "s"), ("  load the package", "load_s", "s"),
            ("    its metadata", "load_metadata_s", "s"), ("    torch's loader", "load_loader_s", "s"),
            ("  first forward", "first_forward_s", "s")]
    lines += ["| step | value |", "|---|---|"]
    for label, key, unit in rows:
        if key in report:
            v = report[key]
            lines.append(f"| {label} | {v:.3g} {unit} |".replace("  |", " |"))
    if report.get("package_contents"):
        lines += ["", "Package contents: " + ", ".join(f"{n} {kind} ({mb:g} MiB)" for kind, (n, mb)
                                                      in report["package_contents"].items())]
    if "graph_error" in report:
        lines += ["", f"**The package did not capture in a CUDA graph:** {report['graph_error']}"]
    if report.get("custom_ops") is not None:
        lines += ["", "Custom ops in the package: " + (", ".join(f"`{o}`" for o in report["custom_ops"]) or "none")]
    if "fresh_wall_s" in report:
        met = report["fresh_wall_s"] <= report["target_s"]
        lines += ["", f"First output of a fresh process: {report['fresh_wall_s']:.1f} s ({'met' if met else 'missed'})."]
    write_text_atomic(out / "aoti.md", "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("profile", help="a deployment profile (a TOML path or a shipped profile's name)")
    p.add_argument("--out", type=Path, required=True, help="folder for the package, aoti.json and aoti.md")
    p.add_argument("--device", default=None, help="device (default: the profile's)")
    p.add_argument("--python", default=sys.executable, help="the interpreter of the fresh process")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds the fresh process may take")
    p.add_argument("--weights", type=Path, default=None, help="the model's weights (default: a random initialisation)")
    p.add_argument("--package", type=Path, default=None,
                   help="an existing package of this profile's model with these --weights (a .pt2, or an engine's "
                        "--aot-package folder holding one): loaded and timed, not built")
    a = p.parse_args(argv)

    from twins_rt.deploy.profile import resolve_profile

    try:
        path = resolve_profile(a.profile)
    except FileNotFoundError as exc:
        p.error(str(exc))
    package = None
    if a.package is not None:
        try:
            package = find_package(a.package)
        except ValueError as exc:
            p.error(str(exc))
    if a.weights is not None and not a.weights.is_file():
        p.error(f"--weights {a.weights}: no such file")
    a.out.mkdir(parents=True, exist_ok=True)
    report = probe(path, a.out, device=a.device, python=a.python, timeout_s=a.timeout, weights=a.weights,
                   package=package)
    write_report(report, a.out)
    print((a.out / "aoti.md").read_text(), end="")
    return 1 if "failed" in report else 0


if __name__ == "__main__":
    sys.exit(main())
