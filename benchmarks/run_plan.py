"""One device job from a plan: the ordered, time-boxed steps of ``benchmarks/plans/<name>.toml``.

    python3 benchmarks/run_plan.py PLAN.toml OUT_DIR [--budget S] [--dry-run]

Results go to ``OUT_DIR/r``; after every step ``OUT_DIR/results.tar.gz`` is rewritten whole, so
a call cut short still brings back what finished. ``OUT_DIR/r/steps.log`` holds every step's
command, limit, output, rc and seconds; ``OUT_DIR/r/steps.json`` the same per step, as data.

Each step runs with its limit cut to what is left of ``--budget`` (a step with under 20 s left
is skipped: the budget skips from the end of the plan); at its limit the step's process group
gets SIGTERM, and SIGKILL 15 s later (compute-sanitizer and ncu defer SIGTERM). Its rc is then
124, or 137 when it had to be killed, as with ``timeout -k 15``. SIGTERM to the runner stops the
running step the same way, packs what finished and exits 143.

A plan (TOML):

    bundle = "kernel-bundle-sm90"      # .device/<bundle>, when carried, is TWINS_RT_KERNEL_BUNDLE
    [commands]                         # argv prefixes a step names as "@name"
    profile = ["python3", "-m", "twins_rt", "profile", "--runs", "20", "--warmup", "3"]

    [[step]]
    name = "probe"                     # unique; what `when` refers to
    limit = 60                         # seconds
    run = ["python3", "benchmarks/capture_probe.py", "--out", "{work}/capture_probe.json"]
    env = { TWINS_RT_EAGER_CUSTOM_OP = "1" }    # optional
    keep_env = true                    # optional: when the step exits 0, its env holds for the rest
    bundle = "kernel-bundle-sm90-b256" # optional: that bundle first in TWINS_RT_KERNEL_BUNDLE
    output = "{work}/memcheck.txt"     # optional: the output to this file (and steps.log), not the console
    tail = 5                           # optional: with output, print its last lines after the step
    when = { failed = "probe" }        # optional: { failed = STEP } (ran, rc != 0), { crashed = STEP }
                                       # (a signal exit >= 128 other than the limit's 137), { exists = PATH }
    profile = { from = "profiles/tiny-640x320.toml", to = "{work}/x.toml", set = { cudnn_benchmark = false } }
                                       # optional: a derived deploy profile, written before the step runs

``{work}`` (the results folder) and ``{out}`` (OUT_DIR) are replaced in every string. Before the
first step the carried ``.device/kernel-bundle-*.tar.xz`` are unpacked (once each) and a carried
``.device/compile-cache.tar.xz`` restored; after the last, torch.compile's cache is packed into
``OUT_DIR/compile-cache.tar.xz`` (``compile_cache.sh``) when the budget leaves time for it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tarfile
import threading
import time
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

from twins_rt._files import write_atomic, write_text_atomic

HERE = Path(__file__).resolve().parent
KILL_AFTER_S = 15  # SIGKILL this long after a step's SIGTERM
PACK_FILE_MAX = 4 * 2**20  # bytes; larger files are listed in left-out.txt, not packed
POLL_S = 0.5  # how often a running step's wait looks at the job's stop flag
MIN_STEP_S = 20  # a step with less of the budget left is skipped
BUDGET_MARGIN_S = 5  # kept back from every step's share, for packing
CACHE_SAVE_S = 180  # the most the compile-cache save at the end may take
WHEN_KINDS = ("failed", "crashed", "exists")
STEP_KEYS = {"name", "limit", "run", "env", "keep_env", "bundle", "output", "tail", "when", "profile"}


class PlanError(ValueError):
    """A plan file that does not say what to run."""


@dataclasses.dataclass(frozen=True)
class Step:
    name: str
    limit: int
    run: tuple[str, ...]
    env: Mapping[str, str] = dataclasses.field(default_factory=dict)
    keep_env: bool = False
    bundle: str | None = None
    output: str | None = None
    tail: int = 0
    when: tuple[str, str] | None = None
    profile: Mapping[str, Any] | None = None


@dataclasses.dataclass(frozen=True)
class Plan:
    path: Path
    steps: tuple[Step, ...]
    bundle: str | None = None


@dataclasses.dataclass
class Outcome:
    name: str
    command: str
    limit: int | None
    rc: int | None  # None: not run
    seconds: float
    skipped: str | None = None  # why it did not run


def _need(ok: bool, where: str, what: str) -> None:
    if not ok:
        raise PlanError(f"{where}: {what}")


def _step(raw: Any, i: int, commands: Mapping[str, list[str]], earlier: list[str]) -> Step:
    where = f"step {i + 1}"
    _need(isinstance(raw, dict), where, "must be a table")
    where = f"step {i + 1} ({raw.get('name', '?')})"
    _need(set(raw) <= STEP_KEYS, where, f"unknown keys {sorted(set(raw) - STEP_KEYS)}")
    name, limit, run = raw.get("name"), raw.get("limit"), raw.get("run")
    _need(isinstance(name, str) and name != "" and name not in earlier, where, "needs a name no earlier step has")
    _need(isinstance(limit, int) and not isinstance(limit, bool) and limit > 0, where, "limit: positive seconds")
    _need(isinstance(run, list) and run != [] and all(isinstance(a, str) for a in run), where,
          "run: a non-empty list of strings")
    argv = list(run)
    if argv[0].startswith("@"):
        _need(argv[0][1:] in commands, where, f"no [commands] entry {argv[0][1:]!r}")
        argv = commands[argv[0][1:]] + argv[1:]
    env = raw.get("env", {})
    _need(isinstance(env, dict) and all(isinstance(v, str) for v in env.values()), where, "env: a table of strings")
    when = raw.get("when")
    if when is not None:
        _need(isinstance(when, dict) and len(when) == 1 and next(iter(when)) in WHEN_KINDS
              and isinstance(next(iter(when.values())), str), where, f"when: one of {WHEN_KINDS} = a string")
        kind, arg = next(iter(when.items()))
        _need(kind == "exists" or arg in earlier, where, f"when: {kind} names no earlier step {arg!r}")
        when = (kind, arg)
    profile = raw.get("profile")
    if profile is not None:
        _need(isinstance(profile, dict) and set(profile) <= {"from", "to", "set"} and {"from", "to"} <= set(profile)
              and isinstance(profile.get("set", {}), dict), where, "profile: { from, to, set }")
    tail = raw.get("tail", 0)
    _need(isinstance(tail, int) and tail >= 0 and (tail == 0 or "output" in raw), where, "tail: lines of output")
    for key in ("bundle", "output"):
        _need(raw.get(key) is None or isinstance(raw[key], str), where, f"{key}: a string")
    _need(isinstance(raw.get("keep_env", False), bool), where, "keep_env: true or false")
    return Step(name=name, limit=limit, run=tuple(argv), env=dict(env), keep_env=raw.get("keep_env", False),
                bundle=raw.get("bundle"), output=raw.get("output"), tail=tail, when=when, profile=profile)


def load_plan(path: Path) -> Plan:
    """The plan at ``path``, every step checked (PlanError names the first bad one)."""
    data = tomllib.loads(Path(path).read_text())
    known = {"description", "bundle", "commands", "step"}
    _need(set(data) <= known, str(path), f"unknown keys {sorted(set(data) - known)}")
    _need(isinstance(data.get("bundle", ""), str), str(path), "bundle: a folder name under .device/")
    commands = data.get("commands", {})
    _need(isinstance(commands, dict) and all(isinstance(v, list) and all(isinstance(a, str) for a in v)
                                             for v in commands.values()), str(path), "[commands]: argv lists")
    raw_steps = data.get("step", [])
    _need(isinstance(raw_steps, list) and raw_steps != [], str(path), "no [[step]]")
    steps: list[Step] = []
    for i, raw in enumerate(raw_steps):
        try:
            steps.append(_step(raw, i, commands, [s.name for s in steps]))
        except PlanError as e:
            raise PlanError(f"{path}: {e}") from None
    return Plan(path=Path(path), steps=tuple(steps), bundle=data.get("bundle"))


class Budget:
    """What is left of the job's seconds; without a total, every limit stands as written."""

    def __init__(self, total_s: float | None) -> None:
        self.end = None if total_s is None else time.monotonic() + total_s

    def cap(self, want: int) -> int | None:
        """``want`` cut to what is left (less the margin), or None when under MIN_STEP_S is left."""
        if self.end is None:
            return want
        left = int(self.end - time.monotonic() - BUDGET_MARGIN_S)
        return None if left < MIN_STEP_S else min(want, left)


class Job:
    """One plan's run into ``out``: ``out/r`` for results, ``out/results.tar.gz`` after each step."""

    def __init__(self, plan: Plan, out: Path, budget: Budget, device_dir: Path) -> None:
        self.plan, self.out, self.budget = plan, out, budget
        self.work = out / "r"
        self.device_dir = device_dir.resolve()
        self.env = dict(os.environ)
        self.outcomes: dict[str, Outcome] = {}
        self.current: subprocess.Popen | None = None  # the step running now
        self.stop_signal: int | None = None  # set by SIGTERM; the job stops at the next check
        self.work.mkdir(parents=True, exist_ok=True)
        self.log = (self.work / "steps.log").open("ab", buffering=0)

    def say(self, line: str, *, stream: IO[str] = sys.stdout) -> None:
        """One line to the console and to steps.log."""
        print(line, file=stream, flush=True)
        self.log.write((line + "\n").encode())

    def fill(self, text: str) -> str:
        return text.replace("{work}", str(self.work)).replace("{out}", str(self.out))

    def pack(self) -> None:
        """``out/results.tar.gz`` of ``out/r``, whole or not at all. A file over PACK_FILE_MAX
        (a saved compile cache is ~90 MB) stays on the machine, named in ``left-out.txt``: one
        such file made the archive too large to come back from the device (16 MiB a file)."""
        big = sorted(p for p in self.work.rglob("*") if p.is_file() and p.stat().st_size > PACK_FILE_MAX)
        listing = self.work / "left-out.txt"
        if big:
            write_text_atomic(listing, "".join(f"{p.relative_to(self.work)}\t{p.stat().st_size}\n" for p in big))

        def keep(info: tarfile.TarInfo) -> tarfile.TarInfo | None:
            return None if info.isfile() and info.size > PACK_FILE_MAX else info

        def write(tmp: Path) -> None:
            with tarfile.open(tmp, "w:gz") as tar:
                tar.add(self.work, arcname=".", filter=keep)
        write_atomic(self.out / "results.tar.gz", write)

    def record(self) -> None:
        rows = [dataclasses.asdict(o) for o in self.outcomes.values()]
        write_text_atomic(self.work / "steps.json", json.dumps(rows, indent=1) + "\n")

    def tool(self, argv: list[str], limit: int, sink: IO[bytes] | None, env: Mapping[str, str] | None = None) -> int:
        """``argv`` in its own process group, its output to steps.log and ``sink`` (the console
        when None), with ``env`` (the job's when None), stopped at ``limit``: 124 after SIGTERM,
        137 when it had to be killed. Nothing starts once the job is told to stop."""
        if self.stop_signal is not None:
            return 128 + self.stop_signal
        try:
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env=self.env if env is None else env, start_new_session=True)
        except OSError as e:  # not found / not executable: the shell's 127 / 126
            self.say(f"{argv[0]}: {e.strerror}", stream=sys.stderr)
            return 127 if isinstance(e, FileNotFoundError) else 126
        to = sink if sink is not None else sys.stdout.buffer
        pump = threading.Thread(target=self._pump, args=(proc.stdout, to), daemon=True)
        pump.start()
        self.current = proc
        try:
            rc = self._wait(proc, limit)
        finally:
            self.current = None
        # a child that left the group may hold the pipe: the step is over regardless
        pump.join(timeout=5)
        return 128 - rc if rc < 0 else rc  # a signal's death as the shell reports it (134: SIGABRT)

    def _pump(self, pipe: IO[bytes], to: IO[bytes]) -> None:
        for chunk in iter(lambda: pipe.read1(65536), b""):
            self.log.write(chunk)
            to.write(chunk)
            to.flush()

    def _wait(self, proc: subprocess.Popen, limit: int) -> int:
        """``proc``'s exit status, or ``_stop``'s once ``limit`` passes or the job is told to stop.
        Polled in slices, so a signal that came between Popen and ``self.current`` still stops it."""
        deadline = time.monotonic() + limit
        while True:
            try:
                return proc.wait(timeout=max(0.0, min(POLL_S, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                if self.stop_signal is not None or time.monotonic() >= deadline:
                    return self._stop(proc)

    @staticmethod
    def _signal_group(proc: subprocess.Popen, sig: int) -> None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:  # the group ended on its own meanwhile
            return

    @classmethod
    def _stop(cls, proc: subprocess.Popen) -> int:
        cls._signal_group(proc, signal.SIGTERM)
        try:
            proc.wait(timeout=KILL_AFTER_S)
            return 124
        except subprocess.TimeoutExpired:
            cls._signal_group(proc, signal.SIGKILL)
            proc.wait()
            return 137

    def setup(self) -> None:
        """device.txt, TORCHINDUCTOR_CACHE_DIR, the carried kernel bundles and compile cache."""
        # torch.compile's cache in a known place, restored from / saved for other leases (compile_cache.sh)
        self.env.setdefault("TORCHINDUCTOR_CACHE_DIR", "/tmp/twins-inductor")
        with (self.work / "device.txt").open("wb") as f:
            self.tool(["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv"], 60, f)
            self.tool(["python3", "-c", "import torch; print('torch', torch.__version__, torch.cuda.get_device_name())"],
                      60, f)
        dev = self.device_dir
        for archive in sorted(dev.glob("kernel-bundle-*.tar.xz")):
            if not (dev / archive.name.removesuffix(".tar.xz")).is_dir():
                self.tool(["tar", "-C", str(dev), "-xJf", str(archive)], 300, None)
        if self.plan.bundle and (dev / self.plan.bundle).is_dir():
            self.env["TWINS_RT_KERNEL_BUNDLE"] = str(dev / self.plan.bundle)
        if (dev / "compile-cache.tar.xz").is_file():
            self.tool(["bash", str(HERE / "compile_cache.sh"), "restore", str(dev / "compile-cache.tar.xz")], 300, None)

    def step_env(self, step: Step) -> dict[str, str]:
        env = {**self.env, **{k: self.fill(v) for k, v in step.env.items()}}
        if step.bundle and (self.device_dir / step.bundle).is_dir():
            # the variant's bundle ahead of the plain one: a module it lacks still loads from the plain one
            env["TWINS_RT_KERNEL_BUNDLE"] = f"{self.device_dir / step.bundle}:{self.env.get('TWINS_RT_KERNEL_BUNDLE', '')}"
        return env

    def due(self, step: Step) -> bool:
        if step.when is None:
            return True
        kind, arg = step.when
        if kind == "exists":
            return Path(self.fill(arg)).exists()
        rc = self.outcomes[arg].rc
        if kind == "failed":
            return rc is not None and rc != 0
        return rc is not None and rc >= 128 and rc != 137  # crashed: a signal, not the limit's kill

    def run_step(self, step: Step) -> Outcome:
        argv = [self.fill(a) for a in step.run]
        command = " ".join(argv)
        if not self.due(step):
            self.say(f"== not due ({step.when[0]} {step.when[1]}): {step.name}")
            return Outcome(step.name, command, None, None, 0.0, skipped="when")
        limit = self.budget.cap(step.limit)
        if limit is None:
            self.say(f"== skipped (budget): {step.limit} {command}", stream=sys.stderr)
            return Outcome(step.name, command, None, None, 0.0, skipped="budget")
        if step.profile is not None:
            # torch comes with it: imported only for plans that derive a profile
            from twins_rt.deploy import load_profile
            from twins_rt.errors import TwinsError

            try:
                prof = load_profile(self.fill(step.profile["from"])).replace(**step.profile.get("set", {}))
                write_text_atomic(Path(self.fill(step.profile["to"])), prof.to_toml())
            except (TwinsError, OSError, TypeError) as e:  # a bad derived profile fails its step, not the job
                self.say(f"== {step.name}: cannot derive {step.profile['to']}: {e}", stream=sys.stderr)
                return Outcome(step.name, command, limit, 2, 0.0)
        env = self.step_env(step)
        self.say(f"== [{time.strftime('%H:%M:%S')}] {step.name}: {command} (limit {limit}s)")
        t0 = time.monotonic()
        if step.output is None:
            rc = self.tool(argv, limit, None, env)
        else:
            with Path(self.fill(step.output)).open("wb") as sink:
                rc = self.tool(argv, limit, sink, env)
        seconds = round(time.monotonic() - t0, 1)
        self.say(f"== rc={rc} {seconds}s [{time.strftime('%H:%M:%S')}]")
        if step.tail and step.output is not None:
            print("\n".join(Path(self.fill(step.output)).read_text(errors="replace").splitlines()[-step.tail:]),
                  flush=True)
        if step.keep_env and rc == 0 and step.env:
            self.env.update({k: self.fill(v) for k, v in step.env.items()})
            self.say("== for the remaining steps: " + " ".join(f"{k}={v}" for k, v in step.env.items()))
        return Outcome(step.name, command, limit, rc, seconds)

    def finish(self) -> None:
        """Pack, then save torch.compile's cache for the next lease when the budget leaves time."""
        self.pack()
        cache = Path(self.env["TORCHINDUCTOR_CACHE_DIR"])
        pack_s = self.budget.cap(CACHE_SAVE_S)
        if cache.is_dir() and pack_s is None:
            self.say(f"== skipped (budget): {CACHE_SAVE_S} compile-cache save", stream=sys.stderr)
        elif cache.is_dir():
            self.tool(["bash", str(HERE / "compile_cache.sh"), "save", str(self.out / "compile-cache.tar.xz")],
                      pack_s + KILL_AFTER_S, None, {**self.env, "PACK_S": str(pack_s)})
            self.pack()
        for p in sorted(self.work.rglob("*"))[:60]:
            print(p.relative_to(self.work))

    def _terminated(self, signum: int, frame: object) -> None:
        """The job itself told to stop. Only a flag and a SIGTERM to the running step's group
        here (each step leads its own session, which would outlive the job): waiting inside a
        signal handler could deadlock on Popen's wait lock. ``tool`` finishes stopping the
        step, and ``run`` packs what finished and exits 128 + signum."""
        self.stop_signal = signum
        if self.current is not None:
            self._signal_group(self.current, signal.SIGTERM)

    def _exit_if_stopped(self) -> None:
        if self.stop_signal is not None:
            self.say(f"== job stopped by signal {self.stop_signal}", stream=sys.stderr)
            self.pack()
            raise SystemExit(128 + self.stop_signal)

    def run(self) -> None:
        signal.signal(signal.SIGTERM, self._terminated)
        self.setup()
        for step in self.plan.steps:
            self.outcomes[step.name] = self.run_step(step)
            self.record()
            self.pack()
            self._exit_if_stopped()
        self.finish()
        self._exit_if_stopped()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("plan", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--budget", type=float, help="seconds for the whole job (default: each step's limit as written)")
    ap.add_argument("--device-dir", type=Path, default=Path(".device"),
                    help="where carried kernel bundles and the compile cache are (default .device)")
    ap.add_argument("--dry-run", action="store_true", help="print the steps and their limits, run nothing")
    args = ap.parse_args(argv)
    try:
        plan = load_plan(args.plan)
    except (PlanError, OSError, tomllib.TOMLDecodeError) as e:
        print(f"run_plan.py: {e}", file=sys.stderr)
        return 2
    if args.dry_run:
        for s in plan.steps:
            cond = f"  [when {s.when[0]} {s.when[1]}]" if s.when else ""
            env = " ".join(f"{k}={v}" for k, v in s.env.items())
            print(f"{s.limit:>4}s {s.name}: {env + ' ' if env else ''}{' '.join(s.run)}{cond}")
        return 0
    Job(plan, args.out.resolve(), Budget(args.budget), args.device_dir).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
