"""``benchmarks/compile_cache.sh``: torch.compile's cache dir saved as one xz archive and
restored into a fresh dir (once), an archive over the size limit refused, and ``gpu_lib.sh``'s
``finish`` (gpu_train_run.sh's end) leaving it beside ``results.tar.gz`` for ``gpu_bg.sh`` to
bring back; the plans' runner does the same (tests/test_run_plan.py)."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "compile_cache.sh"


def _run(*args: str, cache: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache)}
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=120)


def _fake_cache(root: Path) -> dict[str, bytes]:
    files = {"fxgraph/ab/entry": b"graph" * 100, "triton/0/xyz/k.cubin": os.urandom(3000),
             "triton/0/xyz/__grp__k.json": b'{"child_paths": {}}'}
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    return files


def test_save_then_restore_round_trips_the_cache(tmp_path):
    src, dst, archive = tmp_path / "src", tmp_path / "dst", tmp_path / "cc.tar.xz"
    files = _fake_cache(src)
    saved = _run("save", str(archive), cache=src)
    assert saved.returncode == 0, saved.stderr
    assert archive.is_file() and not Path(f"{archive}.part").exists()
    restored = _run("restore", str(archive), cache=dst)
    assert restored.returncode == 0, restored.stderr
    for rel, data in files.items():
        assert (dst / rel).read_bytes() == data
    assert "torch" in (dst / "twins-cache-info.txt").read_text()
    # once per dir: a second restore leaves an entry written since alone
    (dst / "fxgraph/ab/entry").write_bytes(b"newer")
    again = _run("restore", str(archive), cache=dst)
    assert again.returncode == 0 and "already restored" in again.stdout
    assert (dst / "fxgraph/ab/entry").read_bytes() == b"newer"


def test_save_refuses_an_archive_over_the_limit(tmp_path):
    src, archive = tmp_path / "src", tmp_path / "cc.tar.xz"
    _fake_cache(src)
    (src / "triton/0/xyz/big.cubin").write_bytes(os.urandom(2 * 2**20))  # incompressible
    res = _run("save", str(archive), "1", cache=src)  # packs to > 1 MiB
    assert res.returncode == 4 and "over 1 MiB" in res.stderr, res.stderr
    assert not archive.exists() and not Path(f"{archive}.part").exists()
    # far more than xz could bring under the limit: refused before packing
    res = _run("save", str(archive), "0", cache=src)
    assert res.returncode == 4 and "too much to pack into 0 MiB" in res.stderr, res.stderr
    assert not archive.exists() and not Path(f"{archive}.part").exists()


def test_bad_arguments_name_what_was_expected(tmp_path):
    res = _run("load", str(tmp_path / "x"), cache=tmp_path)
    assert res.returncode == 2 and "save or restore" in res.stderr
    missing = _run("restore", str(tmp_path / "none.tar.xz"), cache=tmp_path / "c")
    assert missing.returncode == 3 and "no archive" in missing.stderr


def test_finish_saves_the_cache_beside_the_results(tmp_path):
    """gpu_lib.sh's finish (gpu_train_run.sh ends in it) writes $out/compile-cache.tar.xz."""
    cache, out = tmp_path / "cache", tmp_path / "out"
    _fake_cache(cache)
    script = (f'. "{ROOT}/benchmarks/gpu_lib.sh"; nvidia-smi() {{ echo card; }}; setup "{out}"; '
              f'step 10 true; finish')
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache)}
    res = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (out / "compile-cache.tar.xz").is_file() and (out / "results.tar.gz").is_file()
    assert "compile_cache.sh: saved" in (out / "r" / "steps.log").read_text()


def test_finish_skips_the_cache_save_when_the_budget_is_spent(tmp_path):
    """The save is time-boxed to what is left of BUDGET: with none left, finish packs the
    results and saves no cache (a lease ending mid-save would lose the call's tail)."""
    cache, out = tmp_path / "cache", tmp_path / "out"
    _fake_cache(cache)
    script = (f'. "{ROOT}/benchmarks/gpu_lib.sh"; nvidia-smi() {{ echo card; }}; setup "{out}"; '
              f'step 10 true; finish')
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(cache), "BUDGET": "10"}
    res = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (out / "results.tar.gz").is_file() and not (out / "compile-cache.tar.xz").exists()
    assert "skipped (budget): 180 compile-cache save" in res.stderr


def test_a_step_that_ignores_sigterm_is_killed_past_its_limit(tmp_path):
    """``timeout -k``: a tool that traps SIGTERM (compute-sanitizer and ncu defer it) is killed
    15 s after its limit instead of running on into the next steps' budget."""
    out = tmp_path / "out"
    script = (f'. "{ROOT}/benchmarks/gpu_lib.sh"; nvidia-smi() {{ echo card; }}; setup "{out}"; '
              "step 1 bash -c 'trap \"\" TERM; sleep 60'; echo \"rc=$last_rc\"")
    t0 = time.monotonic()
    res = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=120)
    assert time.monotonic() - t0 < 45 and "rc=137" in res.stdout, (res.stdout, res.stderr)
