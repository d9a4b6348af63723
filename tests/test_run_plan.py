"""``benchmarks/run_plan.py``: a plan's steps run in order, each time-boxed (SIGTERM at the limit,
SIGKILL 15 s later, to the whole process group), the budget skipping from the end, a step's
env kept for the rest only when it passes, ``when`` conditions, ``results.tar.gz`` rewritten
after every step, the carried kernel bundles put in front of the plain one, and plans that do
not say what to run refused. Small plans of shell commands; the shipped plans are checked too.
A derived profile (``profile = {...}``) is checked by the session job's test
(tests/test_gpu_fastpath_script.py), whose plan derives one."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tarfile
import time
import tomllib
from pathlib import Path

import pytest

from _bench import BENCHMARKS, ROOT, load_benchmark, script_env

run_plan = load_benchmark("run_plan")


def _plan(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "plan.toml"
    path.write_text(text)
    return path


def _env(tmp_path: Path, **env: str) -> dict[str, str]:
    """The runner's environment: device.txt's card and torch lines from stubs (no torch import)."""
    stubs = tmp_path / "stubs"
    stubs.mkdir(exist_ok=True)
    for name in ("python3", "nvidia-smi"):
        (stubs / name).write_text(f"#!/bin/sh\necho {name}\n")
        (stubs / name).chmod(0o755)
    e = script_env(**{"TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "no-cache"), **env})
    e["PATH"] = f"{stubs}:{e['PATH']}"
    e.pop("TWINS_RT_KERNEL_BUNDLE", None)
    return e


def _run(tmp_path: Path, text: str, *args: str, **env: str) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(BENCHMARKS / "run_plan.py"), str(_plan(tmp_path, text)), str(out), *args],
                          cwd=tmp_path, env=_env(tmp_path, **env), capture_output=True, text=True, timeout=120)
    return proc, out


def _steps(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((out / "r" / "steps.json").read_text())}


def _sh(name: str, script: str, limit: int = 30, extra: str = "") -> str:
    return f'[[step]]\nname = "{name}"\nlimit = {limit}\nrun = ["bash", "-c", {json.dumps(script)}]\n{extra}\n'


def test_steps_run_in_order_and_a_failing_one_does_not_stop_the_rest(tmp_path):
    proc, out = _run(tmp_path, _sh("a", "echo one >> {work}/order; exit 5") + _sh("b", "echo two >> {work}/order"))
    assert proc.returncode == 0, proc.stderr
    assert (out / "r" / "order").read_text().split() == ["one", "two"]
    steps = _steps(out)
    assert steps["a"]["rc"] == 5 and steps["b"]["rc"] == 0 and steps["a"]["seconds"] >= 0
    log = (out / "r" / "steps.log").read_text()
    assert re.search(r"== rc=5 [\d.]+s \[", log) and "a: bash -c echo one" in log and "(limit 30s)" in log


def test_the_archive_is_rewritten_after_every_step(tmp_path):
    """A call cut mid-job still brings back every step that finished before the cut."""
    listing = _sh("list", "tar -tzf {out}/results.tar.gz > {work}/listing.txt")
    proc, out = _run(tmp_path, _sh("one", "echo hi > {work}/one.txt") + listing)
    assert proc.returncode == 0, proc.stderr
    seen = (out / "r" / "listing.txt").read_text().split()
    assert {"./one.txt", "./steps.log", "./steps.json"} <= set(seen)
    assert json.loads(tarfile.open(out / "results.tar.gz").extractfile("./steps.json").read())[0]["name"] == "one"
    assert not list(out.glob("*.part*")), "the archive is written whole, then renamed"


def test_the_budget_skips_steps_from_the_end(tmp_path):
    # 27 s: the first step gets 21 s (less the 5 s margin) cut to its 10; after its 3 s fewer than 20 are left
    proc, out = _run(tmp_path, _sh("first", "sleep 3", limit=10) + _sh("second", "true", limit=5), "--budget", "27")
    assert proc.returncode == 0, proc.stderr
    steps = _steps(out)
    assert steps["first"]["rc"] == 0 and steps["first"]["limit"] == 10
    assert steps["second"]["skipped"] == "budget" and steps["second"]["rc"] is None
    assert "== skipped (budget): 5 bash -c true" in (out / "r" / "steps.log").read_text()
    # the compile-cache save at the end is skipped too (nothing to save here), and no archive is lost
    assert (out / "results.tar.gz").is_file()


def test_limits_are_cut_to_what_the_budget_leaves(tmp_path):
    proc, out = _run(tmp_path, _sh("only", "true", limit=500), "--budget", "100")
    assert proc.returncode == 0, proc.stderr
    assert 90 <= _steps(out)["only"]["limit"] <= 95


ENV_PLAN = (_sh("probe", 'exit "${PROBE_RC:-1}"')
            + _sh("probe-custom-op", '[ "$CUSTOM" = 1 ] && exit "${RETRY_RC:-0}"; exit 9',
                  extra='when = { failed = "probe" }\nenv = { CUSTOM = "1" }\nkeep_env = true')
            + _sh("rest", 'echo "custom=${CUSTOM:-unset}" > {work}/rest.txt'))


@pytest.mark.parametrize("probe_rc, retry_rc, retried, kept", [("1", "0", True, "1"), ("1", "4", True, "unset"),
                                                               ("0", "0", False, "unset")])
def test_a_failing_probe_is_retried_with_its_env_kept_only_when_the_retry_passes(tmp_path, probe_rc, retry_rc,
                                                                                  retried, kept):
    proc, out = _run(tmp_path, ENV_PLAN, PROBE_RC=probe_rc, RETRY_RC=retry_rc)
    assert proc.returncode == 0, proc.stderr
    steps = _steps(out)
    assert (steps["probe-custom-op"]["skipped"] is None) == retried
    if retried:
        assert steps["probe-custom-op"]["rc"] == int(retry_rc)
    assert (out / "r" / "rest.txt").read_text().strip() == f"custom={kept}"
    assert ("== for the remaining steps: CUSTOM=1" in (out / "r" / "steps.log").read_text()) == (kept == "1")


def test_when_exists_and_crashed(tmp_path):
    plan = (_sh("tune", "touch {work}/tuned.toml")
            + _sh("tuned", "true", extra='when = { exists = "{work}/tuned.toml" }')
            + _sh("absent", "true", extra='when = { exists = "{work}/nothing.toml" }')
            + _sh("race", "kill -ABRT $$")
            + _sh("race-again", "true", extra='when = { crashed = "race" }')
            + _sh("slow", "sleep 30", limit=1)
            + _sh("not-a-crash", "true", extra='when = { crashed = "slow" }'))
    proc, out = _run(tmp_path, plan)
    assert proc.returncode == 0, proc.stderr
    steps = _steps(out)
    assert steps["tuned"]["rc"] == 0 and steps["absent"]["skipped"] == "when"
    assert steps["race"]["rc"] == 134 and steps["race-again"]["rc"] == 0
    assert steps["slow"]["rc"] == 124 and steps["not-a-crash"]["skipped"] == "when"


def test_a_step_is_stopped_at_its_limit_with_its_whole_process_group(tmp_path):
    """SIGTERM at the limit (rc 124, as ``timeout``), to the children too: a step's child that
    would run on would take the next steps' GPU and budget."""
    proc, out = _run(tmp_path, _sh("parent", "sleep 60 & echo $! > {work}/child; wait", limit=1)
                     + _sh("next", "true"))
    assert proc.returncode == 0, proc.stderr
    steps = _steps(out)
    assert steps["parent"]["rc"] == 124 and steps["parent"]["seconds"] < 10 and steps["next"]["rc"] == 0
    child = int((out / "r" / "child").read_text())
    time.sleep(0.5)
    state = Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1].split()[0] if Path(f"/proc/{child}").exists() else "gone"
    assert state in ("gone", "Z"), "the step's child outlived its limit"


def test_a_step_that_ignores_sigterm_is_killed_past_its_limit(tmp_path, monkeypatch):
    """compute-sanitizer and ncu defer SIGTERM: the step is killed KILL_AFTER_S (15) after its
    limit (rc 137) instead of running on into the next steps' budget; 1 s here."""
    monkeypatch.setattr(run_plan, "KILL_AFTER_S", 1)
    plan = run_plan.load_plan(_plan(tmp_path, _sh("stubborn", "trap '' TERM; sleep 60", limit=1)))
    job = run_plan.Job(plan, tmp_path / "out", run_plan.Budget(None), tmp_path / ".device")
    t0 = time.monotonic()
    with (tmp_path / "out.txt").open("wb") as sink:
        rc = job.tool(list(plan.steps[0].run), 1, sink)
    assert rc == 137 and time.monotonic() - t0 < 10


def test_a_file_too_large_to_come_back_is_listed_not_packed(tmp_path, monkeypatch):
    """A results file over PACK_FILE_MAX (a saved compile cache) stays out of results.tar.gz,
    which has to come back from the device (16 MiB a file); left-out.txt names it and its size."""
    monkeypatch.setattr(run_plan, "PACK_FILE_MAX", 1000)
    plan = run_plan.load_plan(_plan(tmp_path, _sh("one", "echo hi > {work}/one.txt")))
    job = run_plan.Job(plan, tmp_path / "out", run_plan.Budget(None), tmp_path / ".device")
    (job.work / "cache").mkdir()
    (job.work / "cache" / "big.bin").write_bytes(b"x" * 1001)
    (job.work / "small.txt").write_bytes(b"y" * 1000)
    job.pack()
    with tarfile.open(tmp_path / "out" / "results.tar.gz") as tar:
        names = tar.getnames()
        assert "./small.txt" in names and "./cache/big.bin" not in names
        assert tar.extractfile("./left-out.txt").read().decode() == "cache/big.bin\t1001\n"


def test_a_stopped_job_stops_its_step_and_keeps_what_finished(tmp_path):
    """SIGTERM to the runner (a job cut short): the running step's group goes too, no orphan
    holds the GPU, and the archive has the steps before it."""
    plan = _plan(tmp_path, _sh("one", "echo hi > {work}/one.txt") + _sh("long", "echo $$ > {work}/pid; sleep 60"))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, str(BENCHMARKS / "run_plan.py"), str(plan), str(out)], cwd=tmp_path, env=_env(tmp_path),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pid_file = out / "r" / "pid"
    for _ in range(300):
        if pid_file.is_file() and pid_file.read_text().strip():
            break
        time.sleep(0.1)
    step_pid = int(pid_file.read_text())
    proc.terminate()
    assert proc.wait(timeout=30) == 128 + 15
    time.sleep(0.5)
    assert not Path(f"/proc/{step_pid}").exists() or "Z" in Path(f"/proc/{step_pid}/stat").read_text().rsplit(")", 1)[1][:3]
    with tarfile.open(out / "results.tar.gz") as tar:
        assert "./one.txt" in tar.getnames()


def test_a_stop_between_popen_and_its_bookkeeping_still_stops_the_step(tmp_path, monkeypatch):
    """SIGTERM can land after the step's process exists but before the job knows it (a loaded
    CI machine hit that window): the handler only sets the flag, and the step's wait sees it,
    stops the group, and nothing starts after it."""
    plan = run_plan.load_plan(_plan(tmp_path, _sh("long", "echo $$ > {work}/pid; sleep 60")))
    job = run_plan.Job(plan, tmp_path / "out", run_plan.Budget(None), tmp_path / ".device")
    real_popen = run_plan.subprocess.Popen

    def popen_then_signal(*args, **kwargs):
        proc = real_popen(*args, **kwargs)
        job._terminated(15, None)  # as if delivered here: job.current is still None
        return proc

    monkeypatch.setattr(run_plan.subprocess, "Popen", popen_then_signal)
    t0 = time.monotonic()
    with (tmp_path / "out.txt").open("wb") as sink:
        rc = job.tool(["bash", "-c", "sleep 60"], 60, sink)
    assert rc == 124 and time.monotonic() - t0 < 10
    assert job.tool(["touch", str(tmp_path / "ran")], 60, None) == 128 + 15 and not (tmp_path / "ran").exists()
    with pytest.raises(SystemExit) as stopped:
        job._exit_if_stopped()
    assert stopped.value.code == 128 + 15


def test_a_profile_that_cannot_be_derived_fails_its_step_not_the_job(tmp_path):
    plan = run_plan.load_plan(_plan(tmp_path, _sh("ab", "touch {work}/ran", extra=(
        f'profile = {{ from = "{ROOT}/profiles/tiny-640x320.toml", to = "{{work}}/off.toml", set = {{ bogus = 1 }} }}'))))
    job = run_plan.Job(plan, tmp_path / "out", run_plan.Budget(None), tmp_path / ".device")
    outcome = job.run_step(plan.steps[0])
    assert outcome.rc == 2 and not (tmp_path / "out" / "r" / "ran").exists()
    assert "cannot derive" in (tmp_path / "out" / "r" / "steps.log").read_text()


def test_a_missing_command_is_rc_127_and_the_job_goes_on(tmp_path):
    plan = '[[step]]\nname = "x"\nlimit = 5\nrun = ["no-such-tool-here"]\n' + _sh("after", "true")
    proc, out = _run(tmp_path, plan)
    assert proc.returncode == 0, proc.stderr
    assert _steps(out)["x"]["rc"] == 127 and _steps(out)["after"]["rc"] == 0


def test_output_goes_to_its_file_and_the_log_not_the_console(tmp_path):
    plan = _sh("san", "echo find$((1 + 1)); echo SUMMARY", extra='output = "{work}/memcheck.txt"\ntail = 1')
    proc, out = _run(tmp_path, plan)
    assert (out / "r" / "memcheck.txt").read_text() == "find2\nSUMMARY\n"
    assert "find2" in (out / "r" / "steps.log").read_text()
    assert "find2" not in proc.stdout and "\nSUMMARY\n" in proc.stdout  # only the tail


def test_the_plain_bundle_for_every_step_and_each_variant_first_in_its_step(tmp_path):
    """``bundle`` (plan): TWINS_RT_KERNEL_BUNDLE for every step; ``bundle`` (step): that variant's
    bundle ahead of the plain one, so a module it lacks still loads from the plain one."""
    dev = tmp_path / ".device"
    for name in ("kernel-bundle-sm90", "kernel-bundle-sm90-mathdx", "kernel-bundle-sm90-b256"):
        (dev / name).mkdir(parents=True)
    show = 'echo "$TWINS_RT_KERNEL_BUNDLE ${TWINS_RT_TILE_BLOCK_DIM:-}" > {work}/%s'
    plan = ('bundle = "kernel-bundle-sm90"\n' + _sh("plain", show % "plain")
            + _sh("tile", show % "tile", extra='bundle = "kernel-bundle-sm90-b256"\nenv = { TWINS_RT_TILE_BLOCK_DIM = "256" }')
            + _sh("absent", show % "absent", extra='bundle = "kernel-bundle-sm90-none"')
            + _sh("after", show % "after"))
    proc, out = _run(tmp_path, plan)
    assert proc.returncode == 0, proc.stderr
    read = {n: (out / "r" / n).read_text().strip() for n in ("plain", "tile", "absent", "after")}
    plain = str(dev / "kernel-bundle-sm90")
    assert read["plain"] == read["absent"] == read["after"] == plain
    assert read["tile"] == f"{dev / 'kernel-bundle-sm90-b256'}:{plain} 256"


def test_carried_bundle_archives_are_unpacked_once(tmp_path):
    dev, src = tmp_path / ".device", tmp_path / "src" / "kernel-bundle-sm90-mathdx"
    src.mkdir(parents=True)
    (src / "manifest.json").write_text("{}")
    dev.mkdir()
    subprocess.run(["tar", "-C", str(src.parent), "-cJf", str(dev / "kernel-bundle-sm90-mathdx.tar.xz"), src.name],
                   check=True)
    proc, out = _run(tmp_path, _sh("a", "true"))
    assert proc.returncode == 0, proc.stderr
    assert (dev / "kernel-bundle-sm90-mathdx" / "manifest.json").is_file()


@pytest.mark.parametrize("text, says", [
    ("", "no [[step]]"),
    ('[[step]]\nname = "a"\nlimit = 5\nrun = []\n', "run: a non-empty list"),
    ('[[step]]\nname = "a"\nlimit = 0\nrun = ["true"]\n', "limit: positive seconds"),
    ('[[step]]\nname = "a"\nlimit = 5\nrun = ["true"]\ntimeout = 3\n', "unknown keys ['timeout']"),
    ('[[step]]\nname = "a"\nlimit = 5\nrun = ["true"]\n[[step]]\nname = "a"\nlimit = 5\nrun = ["true"]\n',
     "needs a name no earlier step has"),
    ('[[step]]\nname = "a"\nlimit = 5\nrun = ["true"]\nwhen = { failed = "b" }\n', "names no earlier step 'b'"),
    ('[[step]]\nname = "a"\nlimit = 5\nrun = ["true"]\nwhen = { passed = "a" }\n', "when: one of"),
    ('[[step]]\nname = "a"\nlimit = 5\nrun = ["@profile"]\n', "no [commands] entry 'profile'"),
    ('[[step]]\nname = "a"\nlimit = 5\nrun = ["true"]\ntail = 3\n', "tail: lines of output"),
])
def test_a_plan_that_does_not_say_what_to_run_is_refused(tmp_path, text, says):
    with pytest.raises(run_plan.PlanError, match=re.escape(says)):
        run_plan.load_plan(_plan(tmp_path, text))


def test_the_runner_refuses_a_bad_plan_before_it_starts(tmp_path):
    proc, out = _run(tmp_path, '[[step]]\nname = "a"\nlimit = 5\nrun = ["true"]\nwhen = { failed = "b" }\n')
    assert proc.returncode == 2 and "names no earlier step 'b'" in proc.stderr and not out.exists()
    proc, out = _run(tmp_path, "step = [")
    assert proc.returncode == 2 and "run_plan.py:" in proc.stderr and not out.exists()


def _fake_cache(root: Path) -> None:
    (root / "fxgraph" / "ab").mkdir(parents=True)
    (root / "fxgraph" / "ab" / "entry").write_bytes(b"graph" * 100)


def test_the_compile_cache_is_saved_beside_the_results(tmp_path):
    """The job's end packs torch.compile's cache into OUT/compile-cache.tar.xz (compile_cache.sh),
    for gpu_bg.sh to bring back and the next lease to restore."""
    _fake_cache(tmp_path / "cache")
    proc, out = _run(tmp_path, _sh("a", "true"), TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "cache"))
    assert proc.returncode == 0, proc.stderr
    assert (out / "compile-cache.tar.xz").is_file() and (out / "results.tar.gz").is_file()
    assert "compile_cache.sh: saved" in (out / "r" / "steps.log").read_text()


def test_the_compile_cache_save_is_skipped_when_the_budget_is_spent(tmp_path):
    """With under 20 s of the budget left, the job packs its results and saves no cache (a lease
    ending mid-save would lose the call's tail)."""
    _fake_cache(tmp_path / "cache")
    proc, out = _run(tmp_path, _sh("a", "true"), "--budget", "10", TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "cache"))
    assert proc.returncode == 0, proc.stderr
    assert (out / "results.tar.gz").is_file() and not (out / "compile-cache.tar.xz").exists()
    assert "skipped (budget): 180 compile-cache save" in proc.stderr


@pytest.mark.parametrize("name", ["session", "s0"])
def test_the_shipped_plans_load_and_name_files_that_exist(name):
    plan = run_plan.load_plan(BENCHMARKS / "plans" / f"{name}.toml")
    for step in plan.steps:
        for arg in step.run:
            if arg.startswith(("profiles/", "benchmarks/")):
                assert (ROOT / arg).is_file(), (step.name, arg)
        if step.profile is not None:
            assert (ROOT / step.profile["from"]).is_file()
    assert plan.bundle == "kernel-bundle-sm90"
    assert tomllib.loads((BENCHMARKS / "plans" / f"{name}.toml").read_text())["commands"]["profile"][:4] == \
        ["python3", "-m", "twins_rt", "profile"]


def test_dry_run_lists_the_steps_and_runs_nothing(tmp_path):
    proc, out = _run(tmp_path, _sh("a", "touch {work}/ran", extra='env = { X = "1" }'), "--dry-run")
    assert proc.returncode == 0 and "30s a: X=1 bash -c touch" in proc.stdout and not out.exists()
