"""Compile artefacts per profile and card (twins_rt/deploy/compile_cache.py): a compiled engine
saves what it compiled, a fresh process with an empty inductor cache loads it and its first
call is a cache hit; a file for another setup, or one that fails its checksum, is not loaded."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from twins_rt.deploy import DeployProfile, InferenceEngine
from twins_rt.deploy.compile_cache import CompileCache, cache_key

ROOT = Path(__file__).resolve().parents[1]

# a model with the engine's call signature, small enough to compile in seconds on the CPU
CHILD = textwrap.dedent('''
    import json, sys, time
    import torch
    from torch import nn
    from twins_rt.deploy import DeployProfile, InferenceEngine

    class Toy(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 4, 3, padding=1)

        def forward(self, target, source, iters=2):
            x = self.conv(target - source)
            return {"geometry": [x.sin().mean(1, keepdim=True) * i for i in range(1, iters + 1)]}

    torch.manual_seed(0)
    prof = DeployProfile(name="toy", device="cpu", size=(32, 32), iters=2, compile=True)
    engine = InferenceEngine(prof, model=Toy(), compile_cache=sys.argv[1])
    t, s = engine.example_inputs()
    out = engine(t, s)
    from torch._dynamo.utils import counters
    print("RESULT " + json.dumps({"restored": engine.cache_restored, "saved": str(engine.cache_saved),
                                  "hits": counters["inductor"]["fxgraph_cache_hit"],
                                  "misses": counters["inductor"]["fxgraph_cache_miss"],
                                  "out": out["geometry"][-1].sum().item()}))
''')


def _run_child(tmp_path: Path, cache: Path, inductor_dir: Path) -> dict:
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = dict(os.environ, PYTHONPATH=str(ROOT), TORCHINDUCTOR_CACHE_DIR=str(inductor_dir))
    res = subprocess.run([sys.executable, str(script), str(cache)], env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def test_a_fresh_process_loads_the_artefacts_and_its_compile_hits(tmp_path):
    cache = tmp_path / "cache"
    first = _run_child(tmp_path, cache, tmp_path / "inductor-a")
    assert first["restored"] is False and first["misses"] >= 1 and first["hits"] == 0
    bins, metas = sorted(cache.glob("*.bin")), sorted(cache.glob("*.json"))
    assert len(bins) == len(metas) == 1 and Path(first["saved"]) == bins[0]
    meta = json.loads(metas[0].read_text())
    assert meta["sha256"] == hashlib.sha256(bins[0].read_bytes()).hexdigest()
    assert meta["key"]["profile"]["size"] == [32, 32] and meta["key"]["torch"] == torch.__version__
    from twins_rt.deploy.compile_cache import runtime_digest

    assert meta["key"]["twins_rt"] == runtime_digest()  # another runtime version's artefact is another key
    # another process, inductor's own cache empty: only the saved artefacts can make it a hit
    second = _run_child(tmp_path, cache, tmp_path / "inductor-b")
    assert second["restored"] is True and second["hits"] >= 1 and second["misses"] == 0, second
    assert second["out"] == pytest.approx(first["out"], rel=1e-6)


def _entry(tmp_path: Path, **profile) -> CompileCache:
    prof = DeployProfile(name="p", device="cpu", compile=True, **profile)
    return CompileCache(tmp_path, cache_key(prof, torch.device("cpu")))


def _write(entry: CompileCache, data: bytes, key: dict | None = None) -> None:
    entry.stem.with_suffix(".bin").write_bytes(data)
    entry.stem.with_suffix(".json").write_text(json.dumps(
        {"key": key if key is not None else entry.key, "sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}))


def test_no_entry_is_a_plain_miss(tmp_path):
    assert _entry(tmp_path).restore() is False


def test_the_key_separates_profiles_and_ignores_the_name():
    a = cache_key(DeployProfile(name="a", device="cpu", compile=True), torch.device("cpu"))
    b = cache_key(DeployProfile(name="b", device="cpu", compile=True), torch.device("cpu"))
    c = cache_key(DeployProfile(name="a", device="cpu", compile=True, batch=8), torch.device("cpu"))
    assert a == b and a != c and a["card"].startswith("cpu ")


def test_a_changed_file_is_not_loaded(tmp_path, monkeypatch):
    entry = _entry(tmp_path)
    loaded = []
    monkeypatch.setattr(torch.compiler, "load_cache_artifacts", lambda data: loaded.append(data))
    _write(entry, b"artefacts")
    entry.stem.with_suffix(".bin").write_bytes(b"artefactZ")  # one byte changed after the checksum
    with pytest.warns(UserWarning, match=r"compile cache .*\.json: .*\.bin does not match its SHA-256.*compiling afresh"):
        assert entry.restore() is False
    entry.stem.with_suffix(".bin").write_bytes(b"artefacts")
    assert entry.restore() is True and loaded == [b"artefacts"]  # the control: the intact file loads
    entry.stem.with_suffix(".bin").unlink()
    with pytest.warns(UserWarning, match="are missing"):
        assert entry.restore() is False


def test_a_file_made_for_another_setup_is_not_loaded(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.compiler, "load_cache_artifacts", lambda data: pytest.fail("loaded"))
    entry = _entry(tmp_path)
    other = dict(entry.key, card="NVIDIA H100 80GB HBM3", torch="2.11.0")
    _write(entry, b"artefacts", key=other)
    with pytest.warns(UserWarning, match=r"made for another setup \(card: 'NVIDIA H100 80GB HBM3', here 'cpu .*torch"):
        assert entry.restore() is False
    entry.stem.with_suffix(".json").write_bytes(b"\xff\xfe not json")
    with pytest.warns(UserWarning, match="unreadable"):
        assert entry.restore() is False


def test_a_cache_for_an_uncompiled_profile_is_refused(tmp_path):
    with pytest.raises(ValueError, match="a compile cache needs compile = true"):
        InferenceEngine(DeployProfile(name="eager", device="cpu"), model=torch.nn.Identity(), compile_cache=tmp_path)


def test_infer_refuses_a_compile_cache_without_a_compiled_profile(tmp_path, capsys):
    from twins_rt.cli import main

    img = tmp_path / "a.png"
    import cv2
    import numpy as np

    cv2.imwrite(str(img), np.zeros((32, 64, 3), np.uint8))
    assert main(["infer", "--left", str(img), "--right", str(img), "--compile-cache", str(tmp_path / "c"),
                 "--device", "cpu", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"twins-rt infer: error: --compile-cache {tmp_path / 'c'}: needs a --profile with compile = true "
                   "(none given)"], err
    assert not (tmp_path / "out").exists() and not (tmp_path / "c").exists()


def test_a_cache_path_that_is_a_file_is_refused_before_any_work(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match=f"compile cache {f}: exists and is not a folder"):
        CompileCache(f, {})


def test_the_runtime_digest_follows_the_sources(tmp_path, monkeypatch):
    """The key's ``twins_rt`` field is a digest of the runtime's Python sources: a changed file
    (the ops' registration, the model) is another key, the same tree the same one."""
    from twins_rt.deploy import compile_cache

    tree = tmp_path / "twins_rt" / "deploy"
    tree.mkdir(parents=True)
    (tmp_path / "twins_rt" / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(compile_cache, "__file__", str(tree / "compile_cache.py"))
    digests = []
    for text in ("x = 1\n", "x = 1\n", "x = 2\n"):
        (tmp_path / "twins_rt" / "a.py").write_text(text)
        compile_cache.runtime_digest.cache_clear()
        digests.append(compile_cache.runtime_digest())
    compile_cache.runtime_digest.cache_clear()
    assert digests[0] == digests[1] != digests[2]
