"""``PART=session bash benchmarks/gpu_fastpath.sh OUT`` (the device session's one job: the wrapper
running ``benchmarks/plans/session.toml`` through ``run_plan.py``) here with stub commands
standing in for python3, nvidia-smi, ncu and compute-sanitizer: every step runs in its order, a
failing step does not stop the ones after it, a failing capture probe switches the rest of the
job to the custom-op eager path, and the profile it derives loads."""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile
from pathlib import Path

from _bench import ROOT, script_env
from twins_rt.deploy import load_profile

# each stub call logs "<name> <TWINS_RT_EAGER_CUSTOM_OP> <args>"; the first capture probe (the
# eager autograd.Function path) fails, every run with TWINS_RT_EAGER_CUSTOM_OP=1 passes, and
# `twins-rt check` fails to show that a failing step does not stop the job; the compiled tune
# writes its tuned profile
STUB = """#!/usr/bin/env bash
echo "$(basename "$0") ${TWINS_RT_EAGER_CUSTOM_OP:-0} $*" >> "$STUB_LOG"
case "$*" in
  *capture_probe.py*) [ "${TWINS_RT_EAGER_CUSTOM_OP:-0}" = 1 ] || exit 1 ;;
  *"twins_rt check"*) exit 5 ;;
  *"twins_rt tune"*--try-compile*)  # writes its tuned profile, as the real tune does
    while [ $# -gt 0 ]; do [ "$1" = --out ] && out=$2; shift; done
    mkdir -p "$out" && sed 's/^name = .*/name = "tiny-640x320-compile-tuned"/' profiles/tiny-640x320-compile.toml \
      > "$out/tiny-640x320-compile-tuned.toml" ;;
esac
exit 0
"""


def _run(tmp_path: Path) -> tuple[subprocess.CompletedProcess, list[str], Path]:
    bin_dir, cwd, out = tmp_path / "bin", tmp_path / "tree", tmp_path / "out"
    bin_dir.mkdir()
    for name in ("python3", "nvidia-smi", "ncu", "compute-sanitizer"):
        (bin_dir / name).write_text(STUB)
        (bin_dir / name).chmod(0o755)
    cwd.mkdir()
    for name in ("benchmarks", "profiles"):  # no .device/: no kernel bundle to unpack
        (cwd / name).symlink_to(ROOT / name)
    log = tmp_path / "calls.log"
    # the runner itself on this interpreter (RUNNER_PYTHON): python3 on PATH is the steps' stub
    env = script_env(STUB_LOG=str(log), PART="session", BUDGET="100000", RUNNER_PYTHON=sys.executable,
                     TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "no-compile-cache"))
    env["PATH"] = f"{bin_dir}:{env['PATH']}"
    env.pop("TWINS_RT_EAGER_CUSTOM_OP", None)
    proc = subprocess.run(["bash", "benchmarks/gpu_fastpath.sh", str(out)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)
    return proc, log.read_text().splitlines(), out


def test_session_job_runs_every_step_and_falls_back_to_the_custom_op_path(tmp_path):
    proc, calls, out = _run(tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    steps = (out / "r" / "steps.log").read_text()
    assert "== rc=5" in steps  # the failing check was reported, and the job went on
    probes = [c for c in calls if "capture_probe.py" in c]
    assert probes[0].startswith("python3 0 ") and probes[1].startswith("python3 1 ")
    assert "capture_probe-custom-op.json" in probes[1]
    after = calls[calls.index(probes[1]) + 1:]
    assert after and all(c.split()[1] == "1" for c in after), after  # the rest ran on the custom-op path
    ran = "\n".join(calls)
    for what in ("bench_ops.py --runs 20 --backends warp --out", "--backends opencl --out",
                 "profiles/tiny-640x320-compile.toml --no-reference --twin compiled --breakdown-calls 3 --out",
                 "tiny-640x320-compile-b8.toml --no-reference --twin compiled",
                 "--groups corr,pairwise --backends warp --out",
                 "ncu_ops.py --summarise", "profiler_breakdown.py",
                 "--tool memcheck", "--tool racecheck", "--backbones tiny,small,base,large", "twins_rt tune",
                 "tune profiles/tiny-640x320-compile.toml --try-compile",
                 "--knobs cudnn_benchmark,fused_lookup,channels_last,compile_regions,compile_freezing",
                 "profiles/tiny-640x320-compile-regions.toml --no-reference --twin compiled",
                 "--backbones large,small,base,tiny --precision fp16 --cuda-graph --compile", "first_output.py",
                 "compile_time.py profiles/tiny-640x320-compile.toml"):
        assert what in ran, what
    # batch 8's written profile is the compiled Tiny profile at batch 8, nothing else changed
    b8 = load_profile(out / "r" / "tiny-640x320-compile-b8.toml")
    assert b8 == load_profile(ROOT / "profiles" / "tiny-640x320-compile.toml").replace(
        name="tiny-640x320-compile-b8", batch=8), b8
    for written, base in (("tiny-640x320-volume.toml", "tiny-640x320.toml"),
                          ("tiny-640x320-compile-volume.toml", "tiny-640x320-compile.toml")):
        vol = load_profile(out / "r" / written)
        assert vol.fused_lookup is False and vol.replace(name=base[:-5], fused_lookup=True) == \
            load_profile(ROOT / "profiles" / base), vol
    off = load_profile(out / "r" / "tiny-640x320-no-cudnn-benchmark.toml")
    assert off.cudnn_benchmark is False and off.replace(name="tiny-640x320", cudnn_benchmark=True) == \
        load_profile(ROOT / "profiles" / "tiny-640x320.toml")
    assert "tiny-640x320-no-cudnn-benchmark.toml --no-reference" in ran
    # the one-change A/B profiles: the base profile with only that choice changed
    for written, base, change in (
            ("tiny-640x320-dwconv-cudnn.toml", "tiny-640x320.toml", {"backends": {"depthwise_conv2d": "torch"}}),
            ("tiny-640x320-compile-gather.toml", "tiny-640x320-compile.toml", {"kernels": {"stereo_forward": "gather"}}),
            ("tiny-640x320-compile-previous.toml", "tiny-640x320-compile.toml",
             {"kernels": {"deform_forward": "split", "dwconv_forward": "strips"}}),
            ("tiny-640x320-compile-pairwise.toml", "tiny-640x320-compile.toml",
             {"backends": {"pairwise_sqdiff_linear": "warp"}}),
            ("tiny-640x320-compile-pairwise-px4.toml", "tiny-640x320-compile.toml",
             {"backends": {"pairwise_sqdiff_linear": "warp"}, "kernels": {"pairwise_forward": "px4"}}),
            ("tiny-640x320-compile-window.toml", "tiny-640x320-compile.toml", {"kernels": {"stereo_forward": "window"}}),
            ("tiny-640x320-compile-split4x4.toml", "tiny-640x320-compile.toml", {"kernels": {"deform_forward": "split4x4"}}),
            ("tiny-640x320-compile-attention-vec.toml", "tiny-640x320-compile.toml",
             {"backends": {"linear_attention": "warp"}, "kernels": {"attention_forward": "vec"}}),
            ("tiny-640x320-compile-new.toml", "tiny-640x320-compile.toml",
             {"backends": {"pairwise_sqdiff_linear": "warp"},
              "kernels": {"stereo_forward": "window", "pairwise_forward": "px4", "deform_forward": "split4x4"}})):
        ab = load_profile(out / "r" / written)
        shipped = load_profile(ROOT / "profiles" / base)
        for field, values in change.items():  # a plan's set replaces a table; "auto" is a backend's absence
            def chosen(table):
                return {k: v for k, v in table.items() if v != "auto"}
            assert chosen(getattr(ab, field)) == chosen({**getattr(shipped, field), **values}), (written, getattr(ab, field))
            assert any(getattr(shipped, field).get(k, "auto") != v for k, v in values.items())  # it does change
        assert ab.replace(name=shipped.name, backends=shipped.backends, kernels=shipped.kernels) == shipped, ab
    # CUDA correctness of the defaults and capture, the op rows of the defaults, the shipped
    # compiled profile beside its twin, the new kernels' checks (the matrix stereo backward's
    # too), the compiled profile with them, their op rows, the never-measured compiled batch 8, the AOT package's first output and
    # probe, the profile with each new kernel (the Warp pairwise layer also wide, the vec linear
    # attention), the compiled volume path beside its twin, rows4 at every stage, the
    # sanitizers, the full op table and compiled backbones, batch 8 beside its twin, the in-model breakdowns, the other backwards, the earlier kernels, the 256-thread
    # tile ops, compiled regions beside their twin, then what the last runs measured, one after the
    # other (a short lease gets the first of them)
    lead = [next(i for i, c in enumerate(calls) if what in c) for what in (
        "ops-defaults", "profiles/tiny-640x320-compile.toml --no-reference --twin compiled --breakdown-calls 3",
        "check_cuda_stereo_window.json", "check_cuda_pairwise_px4.json", "check_cuda_deform_split4x4.json",
        "check_cuda_attention_vec.json", "check_cuda_stereo_matrix.json",
        "compile-new.toml --no-reference --breakdown-calls 3",
        "ops-pairwise-px4", "ops-deform-split4x4", "ops-attention-vec", "ops-stereo-matrix",
        "compile-b8.toml --no-reference --out",
        "--modes eager,aot-cold,aot-warm", "aoti_probe.py",
        "compile-window.toml --no-reference --breakdown-calls 3",
        "compile-pairwise.toml --no-reference --breakdown-calls 3",
        "compile-pairwise-px4.toml --no-reference --breakdown-calls 3",
        "compile-split4x4.toml --no-reference --breakdown-calls 3",
        "compile-attention-vec.toml --no-reference --breakdown-calls 3",
        "compile-freezing.toml --no-reference --breakdown-calls 3",
        "compile-volume.toml --no-reference --twin compiled", "ops-dwconv-rows4",
        "--tool memcheck", " --version", "--tool racecheck", "ops-stereo-window",
        "bench_ops.py --runs 20 --backends warp --out",
        "--backbones large,small,base,tiny", "ops-deform-channels",
        "compile-b8.toml --no-reference --twin compiled", "bd-tiny-fp16.txt", "bd-tiny-fp16-stereo-rows.txt",
        "ops-stereo-strips", "ops-stereo-gather", "ops-previous-kernels", "ops-tile256",
        "compile-regions.toml --no-reference --twin compiled", "/op-kernels.md", "op-kernels-stereo-gather",
        "op-kernels-stereo-strips", "bd-tiny-fp16-volume.txt", "bd-tiny-fp16-dwconv-cudnn.txt", "--clock-control none",
        "ncu_ops.py --summarise", "--backbones tiny,small,base,large", "first_output.py profiles/tiny-640x320-compile.toml --out")]
    assert lead == list(range(lead[0], lead[0] + 47)), lead
    assert "--groups corr,attention,depthwise_conv2d,ms_deform_attn,pairwise" in calls[lead[0]]
    # the opt-in kernels' checks and what sessions 20 and 21 measured come last
    last = [next(i for i, c in enumerate(calls) if what in c) for what in (
        "check_cuda_stereo_gather.json", "check_cuda_dwconv_rows2.json", "ops-previous-defaults", "ops-stereo-chunks",
        "ops-dwconv-rows2", "compile-previous.toml --no-reference", "compile-gather.toml --no-reference")]
    later = [c for c in calls[last[-1] + 1:] if "/out/r/" in c]
    assert last == sorted(last) and last[0] > lead[-1] and not later, later
    # the probe times the package the aot-cold row built (its weights and folder), not a new build
    probe = calls[lead[14]]
    assert "--package" in probe and "first-output-aot/aot-package" in probe and "weights-seed0.pt" in probe
    # the profile the compiled tune wrote is profiled at batch 1 and 8 right after it
    tuned = [c for c in calls if "tiny-640x320-compile-tuned.toml --no-reference --batch-sizes 8" in c]
    assert len(tuned) == 1 and calls.index(tuned[0]) == 1 + next(
        i for i, c in enumerate(calls) if "--try-compile" in c)
    # the torch-only compiled twin only in the compiled profile steps (whole, volume, batch 8, regions)
    assert [c for c in calls if "--twin compiled" in c] == [calls[lead[k]] for k in (1, 21, 30, 37)]
    assert all("--twin" in c for c in calls if "twins_rt profile" in c)
    # the racecheck did not crash (stub rc 0): no Warp-only rerun
    assert "kns=cuda_kernel_" not in ran
    rows = json.loads((out / "r" / "steps.json").read_text())
    # nor did the given-package probe fail: no probe of its own build
    assert [r["name"] for r in rows if r["skipped"] == "when"] == ["aoti-probe-build", "racecheck-warp"]
    assert next(r for r in rows if r["name"] == "check")["rc"] == 5
    with tarfile.open(out / "results.tar.gz") as tar:
        assert {"./steps.log", "./steps.json", "./device.txt"} <= set(tar.getnames())


def test_the_wrapper_refuses_a_part_without_a_plan(tmp_path):
    """PART=1-4, s1, s2 were shell plans; they are history now, and naming one says so."""
    for part in ("", "1", "s2"):
        res = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_fastpath.sh"), str(tmp_path / "out")],
                             env=script_env(PART=part), capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and "PART must name a plan" in res.stderr and "session" in res.stderr, res.stderr
    assert not (tmp_path / "out").exists()

