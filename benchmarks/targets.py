"""The fast-path and kernel targets against one device run's results: met or missed, and by how much.

    python benchmarks/targets.py RESULTS_DIR [--out RESULTS_DIR/targets.md]

Reads what the GPU scripts write under ``RESULTS_DIR`` (searched recursively):
``ops/ops.json`` (``bench_ops.py``), every ``profile.json`` (``twins-rt profile``),
``tune-*.json`` (``twins-rt tune``), ``first_output.json`` (``first_output.py``) and
``aoti.json`` (``aoti_probe.py``). Writes one markdown table: each target, the measured
value, whether it is met, and the row it came from. A target whose rows are absent reads
"not measured". Op speed-ups are given twice: from eager calls (host launch work included)
and from CUDA-graph replays (kernel time; ``bench_ops.py``'s third table), because an op that
is fast on the GPU can still lose an eager race to the host.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from twins_rt.ops._spec import bench_case


def _key(op: str, name: str) -> tuple[str, str]:
    """``(group, case)`` of ``ops.json`` rows for the bench case ``name`` of ``op``. Decision:
    each target names a case of the specs' table (``twins_rt.ops._spec.bench_cases``), so a
    renamed or removed case fails here instead of reading "not measured" for ever."""
    case = bench_case(op, name)
    if "ops" not in case.benchmarks:
        raise ValueError(f"bench case {op}/{name} is not run by bench_ops.py: no target can read it")
    return case.op, case.label("ops")


STEREO = _key("corr_lookup_fused", "stereo-640x320-C96-L3-r4")
FLOW = _key("corr_lookup_fused", "flow-640x320/s4-C96-L3-r4")
VOLUME = _key("corr_volume", "stereo-640x320-C96")
VOLUME16 = _key("corr_volume", "stereo-640x320-C96-fp16")
ATTENTION = _key("linear_attention", "N12800-C96")
PAIRWISE = _key("pairwise_sqdiff_linear", "K22-O64-640x320")
PAIRWISE16 = _key("pairwise_sqdiff_linear", "K22-O64-640x320-fp16")
DEFORM = _key("ms_deform_attn", "640x320-N1")
DWCONV = _key("depthwise_conv2d", "convnext-t-s1-640x320-N2")
DWCONV16 = _key("depthwise_conv2d", "convnext-t-s1-640x320-N2-fp16")
#: every case the targets read
CASES = (STEREO, FLOW, VOLUME, VOLUME16, ATTENTION, PAIRWISE, PAIRWISE16, DEFORM, DWCONV, DWCONV16)
#: issue 29's first-output target, seconds from process start
FIRST_OUTPUT_S = 15.0
#: first_output.py's rows that start from saved artefacts (the target's case), by mode
WARM_MODES = {"warm": "compile cache", "aot-warm": "AOT package"}


@dataclass
class Target:
    issue: int
    what: str
    goal: str  # ">= 4" or "<= 0.25"
    value: float | None = None
    source: str = ""

    @property
    def met(self) -> bool | None:
        if self.value is None or math.isnan(self.value):
            return None
        op, bound = self.goal.split()
        return self.value >= float(bound) if op == ">=" else self.value <= float(bound)

    def row(self) -> str:
        value = "not measured" if self.met is None else f"{self.value:.3g}"
        met = {True: "met", False: "missed", None: "-"}[self.met]
        if self.met is False:
            op, bound = self.goal.split()
            ratio = self.value / float(bound) if op == ">=" else float(bound) / self.value
            met += f" ({ratio:.0%} of the target)"
        return f"| {self.issue} | {self.what} | {self.goal} | {value} | {met} | {self.source} |"


class Ops:
    """``ops.json`` rows by (group, case, variant)."""

    def __init__(self, rows: list[dict], source: str) -> None:
        self.rows = {(r["group"], r["case"], r["variant"]): r for r in rows}
        self.source = source

    def ms(self, key: tuple[str, str], variant: str, field: str) -> float | None:
        r = self.rows.get((*key, variant))
        if r is None or r.get("error"):
            return None
        if field in ("fwd_graph", "fwd_bwd_graph"):
            t = r.get("extra", {}).get(field)
        elif field in ("bwd", "bwd_graph"):  # backward alone: forward + backward less the forward
            # (noise can make it <= 0)
            graph = "_graph" if field == "bwd_graph" else ""
            fb, f = self.ms(key, variant, "fwd_bwd" + graph), self.ms(key, variant, "fwd" + graph)
            return None if fb is None or f is None or fb <= f else fb - f
        else:
            t = r.get(field)
        return None if not t else t["median_ms"]

    def value(self, key: tuple[str, str], variant: str, field: str) -> float | None:
        r = self.rows.get((*key, variant))
        return None if r is None or r.get("error") else r.get(field)

    def ratio(self, key, num: tuple[str, str], den: tuple[str, str]) -> float | None:
        """``num`` / ``den``, each a (variant, field) of the same case."""
        a, b = self.ms(key, *num), self.ms(key, *den)
        return None if a is None or b is None or b <= 0 else a / b

    def mem_ratio(self, key, variant: str) -> float | None:
        a, b = self.value(key, variant, "peak_fwd_mb"), self.value(key, "reference", "peak_fwd_mb")
        return None if a is None or b is None or b <= 0 else a / b


def op_targets(ops: Ops, backend: str = "warp") -> list[Target]:
    t: list[Target] = []
    src = ops.source

    def speedups(key, what, goal, *, bwd_goal=None):
        t.append(Target(10, f"{what} fwd, eager", goal, ops.ratio(key, ("reference", "fwd"), (backend, "fwd")), src))
        t.append(Target(10, f"{what} fwd, graph replay", goal,
                        ops.ratio(key, ("reference", "fwd_graph"), (backend, "fwd_graph")), src))
        if bwd_goal:
            t.append(Target(10, f"{what} fwd+bwd, eager", bwd_goal,
                            ops.ratio(key, ("reference", "fwd_bwd"), (backend, "fwd_bwd")), src))
            t.append(Target(10, f"{what} fwd+bwd, graph replay", bwd_goal,
                            ops.ratio(key, ("reference", "fwd_bwd_graph"), (backend, "fwd_bwd_graph")), src))

    speedups(STEREO, "fused stereo lookup speed-up", ">= 4", bwd_goal=">= 2")
    t.append(Target(10, "fused stereo lookup peak memory / reference", "<= 0.25", ops.mem_ratio(STEREO, backend), src))
    speedups(FLOW, "fused flow lookup (stride 4) speed-up", ">= 4")
    t.append(Target(10, "fused flow lookup peak memory / reference", "<= 0.05", ops.mem_ratio(FLOW, backend), src))
    # corr_volume is a ~40 us op: eager times are mostly launch overhead on the host, so the
    # graph-replay ratio (kernels alone) stands beside the eager one
    for field, how in (("fwd", "eager"), ("fwd_graph", "graph replay")):
        t.append(Target(10, f"corr_volume float32 time / torch.matmul, {how}", "<= 1.5",
                        ops.ratio(VOLUME, (backend, field), ("torch.matmul", field)), src))
        t.append(Target(10, f"corr_volume float16 rate / cuBLAS float16, {how}", ">= 0.5",
                        ops.ratio(VOLUME16, ("torch.matmul", field), (backend, field)), src))
    speedups(ATTENTION, "linear_attention N12800 C96 speed-up", ">= 2", bwd_goal=">= 2")
    t.append(Target(10, "linear_attention share of copy bandwidth", ">= 0.3",
                    ops.value(ATTENTION, backend, "fraction_of_limit"), src))
    speedups(PAIRWISE, "pairwise_sqdiff_linear K22 float32 speed-up", ">= 3", bwd_goal=">= 2")
    speedups(PAIRWISE16, "pairwise_sqdiff_linear K22 float16 speed-up", ">= 5")
    t.append(Target(10, "pairwise_sqdiff_linear peak memory / reference", "<= 0.1", ops.mem_ratio(PAIRWISE, backend), src))
    # the runtime's own ops beyond the contract (D-51, D-53): every backward within 1.5x too
    for key, name in ((STEREO, "fused stereo lookup"), (FLOW, "fused flow lookup"), (VOLUME, "corr_volume"),
                      (ATTENTION, "linear_attention"), (PAIRWISE, "pairwise_sqdiff_linear"),
                      (DEFORM, "ms_deform_attn"), (DWCONV, "depthwise_conv2d float32"),
                      (DWCONV16, "depthwise_conv2d float16")):
        for field, how in (("bwd", "eager"), ("bwd_graph", "graph replay")):
            t.append(Target(10, f"{name} backward / reference backward, {how}", "<= 1.5",
                            ops.ratio(key, (backend, field), ("reference", field)), src))
    return t


def _best(profiles: list[tuple[dict, str]], pred) -> tuple[float | None, str]:
    hits = [(r["fps"], f"{src}: {r['profile']} batch {r['batch']}") for r, src in profiles
            if pred(r) and not r.get("error") and r.get("fps") is not None and not math.isnan(r["fps"])]
    return max(hits) if hits else (None, "")


#: rows that time something other than the runtime's own profile: the fp32 eager reference and
#: the torch-only twin (decision D-41) never count towards an FPS target
NOT_THE_RUNTIME = ("reference", "twin")


def _setup(backbone: str, batch: int):
    """The issues' set-up: 640x320 stereo + semantic, 12 iterations, this backbone and batch."""
    return lambda r: (r["backbone"] == backbone and r["batch"] == batch
                      and list(r.get("size", ())) == [640, 320] and r.get("iters") == 12
                      and r.get("geometry") == "stereo" and r.get("parsing") == "semantic")


def twin_ratio(profiles: list[tuple[dict, str]], pred) -> tuple[float | None, str]:
    """``profile FPS / its twin's FPS`` of the FASTEST profile row ``pred`` takes whose twin
    (``twin_of``, same batch) was timed in the same file (not the best ratio: a slow profile
    beside a slow twin is not what a user would deploy)."""
    hits = []
    for r, src in profiles:
        if r.get("role") != "twin" or not pred(r) or r.get("error") or not r.get("fps"):
            continue
        own = [p for p, s in profiles if s == src and p.get("profile") == r.get("twin_of")
               and p.get("batch") == r["batch"] and not p.get("error") and p.get("fps")]
        hits += [(p["fps"], p["fps"] / r["fps"], f"{src}: {p['profile']} / {r['profile']} batch {r['batch']}")
                 for p in own if not math.isnan(p["fps"]) and not math.isnan(r["fps"])]
    if not hits:
        return None, ""
    _, ratio, src = max(hits)
    return ratio, src


def fps_targets(profiles: list[tuple[dict, str]], tunes: list[tuple[dict, str]]) -> list[Target]:
    def own(backbone, batch):
        setup = _setup(backbone, batch)
        return lambda r: setup(r) and r.get("role") not in NOT_THE_RUNTIME

    t = []
    for what, pred, goal in (("TwInS-Tiny 640x320 batch 1, FPS", own("tiny", 1), ">= 150"),
                             ("TwInS-Large 640x320 batch 1, FPS", own("large", 1), ">= 110"),
                             ("TwInS-Tiny 640x320 batch 8, img/s", own("tiny", 8), ">= 300")):
        value, src = _best(profiles, pred)
        t.append(Target(29, what, goal, value, src))
    for batch in (1, 8):
        value, src = twin_ratio(profiles, _setup("tiny", batch))
        t.append(Target(29, f"TwInS-Tiny batch {batch} / its torch-only compiled twin, FPS ratio", ">= 1.2", value, src))
    best = max(((d["speedup"], src) for d, src in tunes if "speedup" in d), default=(None, ""))
    t.append(Target(9, "tuned profile over fp32 eager", ">= 4", best[0], best[1]))
    return t


def first_output_targets(root: Path) -> list[Target]:
    """Process start -> first output from saved artefacts: the fastest successful row of each
    warm mode of every ``first_output.json`` (``infer`` in a fresh process), and the fresh
    process of every ``aoti.json`` (``aoti_probe.py``: load the package, one forward)."""
    best: dict[str, tuple[float, str]] = {}
    for path in sorted(root.rglob("first_output.json")):
        for r in json.loads(path.read_text()).get("rows", []):
            mode, wall = r.get("mode"), r.get("wall_s")
            if mode in WARM_MODES and r.get("rc") == 0 and wall is not None and wall < best.get(mode, (math.inf,))[0]:
                best[mode] = (wall, f"{path.relative_to(root)}: {mode}")
    for path in sorted(root.rglob("aoti.json")):
        r = json.loads(path.read_text())
        wall = r.get("fresh_wall_s")
        if "failed" not in r and wall is not None and wall < best.get("aoti", (math.inf,))[0]:
            best["aoti"] = (wall, f"{path.relative_to(root)}: fresh process")
    whats = {**{m: f"process start -> first output, {how} (`infer`), s" for m, how in WARM_MODES.items()},
             "aoti": "process start -> first output, AOT package (a fresh process loading it), s"}
    return [Target(29, what, f"<= {FIRST_OUTPUT_S:g}", *best.get(mode, (None, ""))) for mode, what in whats.items()]


#: the op tables the kernel targets are read from, first found first (folder names of a plan's steps)
MAIN_OPS = ("ops", "ops-defaults")


def collect(root: Path) -> tuple[list[Ops], list[tuple[dict, str]], list[tuple[dict, str]]]:
    ops = [Ops(json.loads(p.read_text())["rows"], str(p.relative_to(root))) for p in sorted(root.rglob("ops.json"))]
    profiles = [(r, str(p.relative_to(root))) for p in sorted(root.rglob("profile.json"))
                for r in json.loads(p.read_text())]
    tunes = [(json.loads(p.read_text()), str(p.relative_to(root))) for p in sorted(root.rglob("tune-*.json"))
             if not p.name.endswith("-trials.json")]  # the trials kept as the search ran: a list, no speed-up
    return ops, profiles, tunes


def report(root: Path) -> str:
    ops, profiles, tunes = collect(root)
    targets = fps_targets(profiles, tunes) + first_output_targets(root)
    # the full op table, else the table of the default kernels (a short lease's), else the first:
    # an opt-in kernel's table is not what a user runs
    named = {Path(o.source).parent.name: o for o in ops}
    main_ops = next((named[n] for n in MAIN_OPS if n in named), ops[0] if ops else Ops([], "-"))
    targets += op_targets(main_ops)
    lines = [f"# Fast-path and kernel targets: {root}", "",
             "| issue | target | goal | measured | result | source |", "|---|---|---|---|---|---|"]
    lines += [x.row() for x in targets]
    met = sum(x.met is True for x in targets)
    missed = sum(x.met is False for x in targets)
    lines += ["", f"{met} met, {missed} missed, {len(targets) - met - missed} not measured."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path, help="a device run's results folder")
    p.add_argument("--out", type=Path, default=None, help="markdown file (default: RESULTS/targets.md)")
    a = p.parse_args(argv)
    if not a.results.is_dir():
        p.error(f"results must be a folder, got {str(a.results)!r}")
    text = report(a.results)
    out = a.out or a.results / "targets.md"
    out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
