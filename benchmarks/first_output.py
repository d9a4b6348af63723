"""Process start -> first output of a deployment: ``twins-rt infer`` on one pair, in fresh processes.

    python benchmarks/first_output.py profiles/tiny-640x320-compile.toml --out first-output

Three rows, each a new process with an EMPTY inductor cache (``TORCHINDUCTOR_CACHE_DIR``) and an
empty Warp kernel cache (``WARP_CACHE_PATH``), as on a fresh machine; the Warp kernels come from
``TWINS_RT_KERNEL_BUNDLE`` when it is set (a bundle's cubins: nothing compiled):

- ``cold``: the compiled profile with an empty ``--compile-cache`` folder: a cold compile, whose
  artefacts are saved there;
- ``warm``: the same, with the folder the cold row filled: what a deployment's later starts pay;
- ``eager``: the profile with ``compile = false`` (no compile at all), for scale;
- ``aot-cold`` / ``aot-warm``: the compiled profile with an ``--aot-package`` folder (decision
  D-54), empty (the package is built: an export and an AOTInductor compile), then filled (the
  package is loaded: no compile).

A package holds the weights, so every row reads one weights file, a seeded initialisation
written once (``weights-seed0.pt``): the rows load the same model the same way. The compile
cache and package folders under ``--out`` must start empty (a rerun into the same ``--out``
is refused: its cold rows would not be cold).

``--modes`` runs some of the rows (a warm row with its cold one). The parent times from just before spawning to the process's exit (the outputs written); the
row also gives the pair's own seconds as ``infer`` reports them. Writes ``first_output.json``
and ``first_output.md``; the target is a warm start of at most :data:`TARGET_S` seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

TARGET_S = 15.0
#: the rows, in the order they run
MODES = ("cold", "warm", "eager", "aot-cold", "aot-warm")
PAIR_LINE = re.compile(r"pair 1/1 .*: ([0-9.]+) s")


def write_pair(folder: Path, width: int, height: int) -> tuple[Path, Path]:
    """A random stereo pair (the second image the first shifted by 4 px) as PNG files."""
    import cv2
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    left = (rng.random((height, width + 4, 3)) * 255).astype(np.uint8)
    paths = (folder / "left.png", folder / "right.png")
    cv2.imwrite(str(paths[0]), left[:, 4:])
    cv2.imwrite(str(paths[1]), left[:, :-4])
    return paths


def measure(argv: list[str], env: dict, *, timeout_s: float) -> dict:
    """Run ``argv`` once; wall seconds from spawn to exit, the pair's seconds, rc, the tail of stderr."""
    t0 = time.perf_counter()
    try:
        res = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"rc": None, "wall_s": time.perf_counter() - t0, "pair_s": None, "error": f"timed out after {timeout_s} s"}
    wall = time.perf_counter() - t0
    found = PAIR_LINE.search(res.stdout + res.stderr)
    return {"rc": res.returncode, "wall_s": wall, "pair_s": float(found.group(1)) if found else None,
            "error": "" if res.returncode == 0 else (res.stderr.strip().splitlines() or ["?"])[-1][:300],
            "stderr": res.stderr}


#: lines of a failed row's stderr kept in ``<mode>.stderr.txt`` (its traceback; the error line
#: alone, which the report shows, rarely says where)
STDERR_LINES = 400


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("profile", type=Path, help="a compiled deployment profile (compile = true)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--python", default=sys.executable, help="the interpreter the measured processes run")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds a row may take")
    p.add_argument("--modes", default=",".join(MODES),
                   help=f"comma-separated rows to run, in this order: {', '.join(MODES)} (default: all; "
                        "a warm row needs its cold row, which fills its folder)")
    a = p.parse_args(argv)
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        p.error(f"--modes: {', '.join(map(repr, unknown)) or 'none given'}; the rows are {', '.join(MODES)}")
    for warm, cold in (("warm", "cold"), ("aot-warm", "aot-cold")):
        if warm in modes and cold not in modes:
            p.error(f"--modes: {warm} needs {cold} (the cold row fills the folder the warm row reads)")

    from twins_rt.deploy import load_profile

    prof = load_profile(a.profile)
    if not prof.compile:
        p.error(f"{a.profile}: not a compiled profile (compile = false): nothing to cache")
    a.out.mkdir(parents=True, exist_ok=True)
    left, right = write_pair(a.out / "pair", prof.width, prof.height)
    eager = a.out / f"{prof.name}-eager.toml"
    eager.write_text(prof.replace(name=f"{prof.name}-eager", compile=False, compile_freezing=False,
                                  compile_regions=False).to_toml())
    cache, packages = a.out / "compile-cache", a.out / "aot-package"
    for folder in (cache, packages):  # a cold row must start cold
        if folder.exists() and any(folder.iterdir()):
            p.error(f"--out {a.out}: {folder.name}/ is not empty (an earlier run's); give a new --out")
    weights = ["--weights", str(seeded_weights(prof, a.out / "weights-seed0.pt"))]
    rows = []
    for mode, profile_path, flags in (("cold", a.profile, ["--compile-cache", str(cache)]),
                                      ("warm", a.profile, ["--compile-cache", str(cache)]), ("eager", eager, []),
                                      ("aot-cold", a.profile, ["--aot-package", str(packages)]),
                                      ("aot-warm", a.profile, ["--aot-package", str(packages)])):
        if mode not in modes:
            continue
        flags = [*flags, *weights]
        scratch = Path(tempfile.mkdtemp(prefix=f"first-output-{mode}-"))
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(scratch / "inductor"), WARP_CACHE_PATH=str(scratch / "warp"),
                   PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
        cmd = [a.python, "-m", "twins_rt", "infer", "--profile", str(profile_path), "--left", str(left), "--right",
               str(right), "--no-progress", "--out", str(a.out / f"out-{mode}"), *flags]
        measured = measure(cmd, env, timeout_s=a.timeout)
        stderr = measured.pop("stderr", "")
        if measured["rc"] != 0 and stderr:
            (a.out / f"{mode}.stderr.txt").write_text("\n".join(stderr.splitlines()[-STDERR_LINES:]) + "\n")
        row = {"mode": mode, "profile": str(profile_path), **measured, **startup_of(a.out / f"out-{mode}" / "infer.json")}
        rows.append(row)
        print(f"{mode}: {row}", flush=True)
        write_report(rows, a.out, bundle=os.environ.get("TWINS_RT_KERNEL_BUNDLE", ""))
    return 0 if all(r["rc"] == 0 for r in rows) else 1


def seeded_weights(prof, path: Path) -> Path:
    """The profile's model, initialised from seed 0, as a bare state dict at ``path`` (kept when
    it is there already): the one set of weights every row reads."""
    if not path.exists():
        import torch

        from twins_rt._files import write_atomic
        from twins_rt.deploy.engine import build_model

        torch.manual_seed(0)
        state = build_model(prof).state_dict()
        write_atomic(path, lambda tmp: torch.save(state, tmp))
    return path


def startup_of(infer_json: Path) -> dict:
    """``infer.json``'s ``startup`` seconds (the process's start to the infer call, the model, the
    engine) as ``before_s`` / ``model_s`` / ``engine_s``, and ``model_built`` (False where an AOT
    package stood for the model, D-74); nothing for a row that wrote none."""
    if not infer_json.is_file():
        return {}
    report = json.loads(infer_json.read_text())
    startup = report.get("startup") or {}
    found = {k: startup[k] for k in ("before_s", "model_s", "engine_s") if startup.get(k) is not None}
    if isinstance(report.get("model_built"), bool):
        found["model_built"] = report["model_built"]
    return found


def _s(row: dict, key: str) -> str:
    return "-" if row.get(key) is None else f"{row[key]:.2f}"


def write_report(rows: list[dict], out: Path, *, bundle: str) -> None:
    (out / "first_output.json").write_text(json.dumps({"target_s": TARGET_S, "kernel_bundle": bundle, "rows": rows},
                                                      indent=1))
    lines = [f"Process start -> first output (`twins-rt infer`, one pair; empty inductor and Warp caches; Warp "
             f"kernels from {'the bundle ' + bundle if bundle else 'a JIT compile'}). Target: warm (compile cache or "
             f"AOT package) <= {TARGET_S:g} s.",
             "", "Where the wall time went, as infer reports it: its start (interpreter and imports), the weights "
             "and model, the engine, the pair (the first call's compile, cache load or package load, the forward, "
             "the files); the rest is the process's exit and the parent's spawn.",
             "", "| start | wall s | imports s | model s | engine s | pair s | rc | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        warm = r["mode"] in ("warm", "aot-warm")
        note = r["error"] or ("target met" if warm and r["wall_s"] <= TARGET_S else "target missed" if warm else "")
        if r.get("model_built") is False:
            note = f"{note}; no model built (the package stood for it)".lstrip("; ")
        lines.append(f"| {r['mode']} | {r['wall_s']:.1f} | {_s(r, 'before_s')} | {_s(r, 'model_s')} | "
                     f"{_s(r, 'engine_s')} | {_s(r, 'pair_s')} | {r['rc']} | {note} |")
    (out / "first_output.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
