"""benchmarks/first_output.py: three fresh processes (cold compile into an empty compile cache,
warm from it, eager), each with empty inductor and Warp caches of its own; the report names
the warm row against the target. A stub interpreter stands in for the real, minutes-long
CPU compile (the cache itself is tested end to end in test_compile_cache.py)."""

from __future__ import annotations

import json
import sys

from pathlib import Path

import pytest
import torch

from _bench import load_benchmark
from twins_rt.deploy import DeployProfile

STUB = '''
import json, os, sys
from pathlib import Path
args = sys.argv[1:]
log = Path(os.environ["STUB_LOG"])
inductor = Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])
record = {"args": args, "inductor": str(inductor), "inductor_existed": inductor.exists(),
          "warp": os.environ["WARP_CACHE_PATH"]}
with log.open("a") as f:
    f.write(json.dumps(record) + "\\n")
if "--compile-cache" in args:
    cache = Path(args[args.index("--compile-cache") + 1])
    cache.mkdir(parents=True, exist_ok=True)
    (cache / "entry.bin").write_bytes(b"x")
if "--aot-package" in args and os.environ.get("STUB_FAIL_AOT"):
    sys.stderr.write("Traceback (most recent call last):\\n  File 'engine.py', line 1\\n" * 300
                     + "RuntimeError: CUDA error: an illegal memory access was encountered\\n")
    sys.exit(1)
print("pair 1/1 left: 0.25 s")
out = Path(args[args.index("--out") + 1])
out.mkdir(parents=True, exist_ok=True)
(out / "infer.json").write_text(json.dumps({"startup": {"before_s": 3.5, "model_s": 1.25, "engine_s": 0.5},
                                           "model_built": not str(out).endswith("aot-warm")}))
'''


def _stub_interpreter(tmp_path: Path, monkeypatch) -> tuple[Path, Path]:
    """An interpreter that runs :data:`STUB` (logging each call to ``STUB_LOG``) and a compiled
    CPU profile for it."""
    stub = tmp_path / "stub.py"
    stub.write_text(STUB)
    launcher = tmp_path / "python"
    launcher.write_text(f"#!/bin/sh\nexec {sys.executable} {stub} \"$@\"\n")
    launcher.chmod(0o755)
    toml = tmp_path / "c.toml"
    toml.write_text(DeployProfile(name="c", device="cpu", compile=True, size=(64, 32)).to_toml())
    monkeypatch.setenv("STUB_LOG", str(tmp_path / "log.jsonl"))
    return launcher, toml


def test_cold_warm_and_eager_rows_in_fresh_processes(tmp_path, monkeypatch):
    mod = load_benchmark("first_output")
    launcher, toml = _stub_interpreter(tmp_path, monkeypatch)
    assert mod.main([str(toml), "--out", str(tmp_path / "out"), "--python", str(launcher)]) == 0
    calls = [json.loads(ln) for ln in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(calls) == 5 and len({c["inductor"] for c in calls}) == 5 and len({c["warp"] for c in calls}) == 5
    assert not any(c["inductor_existed"] for c in calls)  # every process starts with an empty inductor cache
    cold, warm, eager, aot_cold, aot_warm = (c["args"] for c in calls)
    # the package rows: one folder for both; every row reads one seeded weights file (a package
    # holds the weights, and the rows load the same model the same way)
    assert aot_cold[aot_cold.index("--out") + 2:] == aot_warm[aot_warm.index("--out") + 2:]
    weights = Path(aot_cold[aot_cold.index("--weights") + 1])
    assert "--aot-package" in aot_cold and "--compile-cache" not in aot_cold and weights.is_file()
    assert all(c[c.index("--weights") + 1] == str(weights) for c in (cold, warm, eager, aot_warm))
    assert set(torch.load(weights, weights_only=True)) >= {"encoder.stem.0.weight"}
    out_flag = cold.index("--out")
    assert cold[:out_flag] == warm[:out_flag] and "--compile-cache" in cold and "--compile-cache" not in eager
    assert cold[:4] == ["-m", "twins_rt", "infer", "--profile"]
    from twins_rt.deploy import load_profile

    assert load_profile(eager[eager.index("--profile") + 1]).compile is False
    report = json.loads((tmp_path / "out" / "first_output.json").read_text())
    assert [r["mode"] for r in report["rows"]] == ["cold", "warm", "eager", "aot-cold", "aot-warm"]
    assert all(r["rc"] == 0 and r["pair_s"] == 0.25 and r["wall_s"] > 0 for r in report["rows"])
    # infer.json's startup seconds ride along in each row and the table
    assert all((r["before_s"], r["model_s"], r["engine_s"]) == (3.5, 1.25, 0.5) for r in report["rows"])
    md = (tmp_path / "out" / "first_output.md").read_text()
    assert "| warm | " in md and "| aot-warm | " in md and ("target met" in md or "target missed" in md)
    assert "| 3.50 | 1.25 | 0.50 | 0.25 | 0 |" in md
    # whether the model was built rides along too (an AOT row's package can stand for it, D-74)
    assert [r["model_built"] for r in report["rows"]] == [True, True, True, True, False]
    assert md.count("no model built (the package stood for it)") == 1


def test_modes_run_some_rows_in_order_and_a_warm_row_needs_its_cold_one(tmp_path, monkeypatch):
    mod = load_benchmark("first_output")
    launcher, toml = _stub_interpreter(tmp_path, monkeypatch)
    assert mod.main([str(toml), "--out", str(tmp_path / "out"), "--python", str(launcher),
                     "--modes", "aot-warm,eager,aot-cold"]) == 0
    report = json.loads((tmp_path / "out" / "first_output.json").read_text())
    assert [r["mode"] for r in report["rows"]] == ["eager", "aot-cold", "aot-warm"]  # the canonical order
    assert len((tmp_path / "log.jsonl").read_text().splitlines()) == 3
    for bad in ("warm", "aot-warm", "eager,tepid", ""):
        with pytest.raises(SystemExit):
            mod.main([str(toml), "--out", str(tmp_path / f"out-{bad or 'none'}"), "--modes", bad])


def test_a_rerun_into_the_same_out_is_refused(tmp_path):
    """Its cold rows would load what the first run left: not cold."""
    mod = load_benchmark("first_output")
    toml = tmp_path / "c.toml"
    toml.write_text(DeployProfile(name="c", device="cpu", compile=True, size=(64, 32)).to_toml())
    (tmp_path / "out" / "aot-package").mkdir(parents=True)
    (tmp_path / "out" / "aot-package" / "x.json").write_text("{}")
    with pytest.raises(SystemExit):
        mod.main([str(toml), "--out", str(tmp_path / "out")])


def test_an_eager_profile_is_refused(tmp_path):
    mod = load_benchmark("first_output")
    toml = tmp_path / "e.toml"
    toml.write_text(DeployProfile(name="e", device="cpu").to_toml())
    with pytest.raises(SystemExit):
        mod.main([str(toml), "--out", str(tmp_path / "out")])


def test_a_failed_row_keeps_its_stderr_tail_beside_the_report(tmp_path, monkeypatch):
    """The report shows a failed row's last stderr line; its traceback goes to ``<mode>.stderr.txt``
    (the last ``STDERR_LINES`` lines), and a row that passed leaves no such file."""
    mod = load_benchmark("first_output")
    launcher, toml = _stub_interpreter(tmp_path, monkeypatch)
    monkeypatch.setenv("STUB_FAIL_AOT", "1")
    out = tmp_path / "out"
    assert mod.main([str(toml), "--out", str(out), "--python", str(launcher), "--modes", "eager,aot-cold"]) == 1
    rows = json.loads((out / "first_output.json").read_text())["rows"]
    assert [(r["mode"], r["rc"]) for r in rows] == [("eager", 0), ("aot-cold", 1)]
    assert rows[1]["error"] == "RuntimeError: CUDA error: an illegal memory access was encountered"
    assert "stderr" not in rows[1]  # the tail is in its file, not in the JSON
    kept = (out / "aot-cold.stderr.txt").read_text().splitlines()
    assert len(kept) == mod.STDERR_LINES and kept[-1] == rows[1]["error"] and kept[0].startswith("  File")
    assert not (out / "eager.stderr.txt").exists()
