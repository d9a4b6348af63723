"""Training throughput from a ``twins-rt train`` log: pairs per second per process (segment).

``python3 benchmarks/train_throughput.py RUN/log.jsonl --batch-size 8 [--labels compiled,eager] [--json OUT]``

A log continued with ``--resume`` holds one segment per process: each record's ``start_step``
names its process (older logs: a drop in ``time``, which restarts per process). Per segment:
the time of the first record (which includes start-up and, with ``--compile``, the compile),
then the steady rate over the records after it and the median of the per-interval rates.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def segments(records: list[dict]) -> list[list[dict]]:
    """One list per process: records carry ``start_step`` (the step the process started from);
    logs written before that field split where ``time`` (seconds since the process's loop
    began) goes down, which misses a resume whose first record comes later than the previous
    process's last one."""
    out: list[list[dict]] = []
    for r in records:
        if not out:
            out.append([])
        else:
            prev = out[-1][-1]
            if ("start_step" in r and r.get("start_step") != prev.get("start_step")) or r["time"] < prev["time"]:
                out.append([])
        out[-1].append(r)
    return out


def summarise(records: list[dict], batch_size: int) -> list[dict]:
    rows = []
    for seg in segments(records):
        rates = [batch_size * (b["step"] - a["step"]) / (b["time"] - a["time"])
                 for a, b in zip(seg, seg[1:]) if b["time"] > a["time"] and b["step"] > a["step"]]
        steady = seg[-1]["time"] - seg[0]["time"]
        rows.append({
            "first_step": seg[0]["step"], "last_step": seg[-1]["step"], "seconds": round(seg[-1]["time"], 1),
            "first_record_s": round(seg[0]["time"], 1),
            "steady_pairs_per_s": round(batch_size * (seg[-1]["step"] - seg[0]["step"]) / steady, 2) if steady > 0 else None,
            "median_interval_pairs_per_s": round(statistics.median(rates), 2) if rates else None,
        })
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", type=Path)
    p.add_argument("--batch-size", type=int, required=True)
    p.add_argument("--labels", default="", help="comma-separated names for the segments")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    if a.batch_size < 1:
        p.error(f"--batch-size: expected an integer >= 1, got {a.batch_size}")
    records = [json.loads(line) for line in a.log.read_text().splitlines() if line.strip()]
    records = [r for r in records if "time" in r and "step" in r]
    if not records:
        p.error(f"log: no records with 'step' and 'time' in {a.log}")
    rows = summarise(records, a.batch_size)
    labels = a.labels.split(",") if a.labels else []
    print("| segment | steps | seconds | first record at | steady pairs/s | median interval pairs/s |")
    print("|---|---|---|---|---|---|")
    for i, r in enumerate(rows):
        r["label"] = labels[i] if i < len(labels) else str(i + 1)
        print(f"| {r['label']} | {r['first_step']}-{r['last_step']} | {r['seconds']} | {r['first_record_s']} s "
              f"| {r['steady_pairs_per_s']} | {r['median_interval_pairs_per_s']} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
