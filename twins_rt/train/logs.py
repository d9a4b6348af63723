"""JSONL training logs and the loss-curve picture."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

from twins_rt.errors import TwinsError

log = logging.getLogger(__name__)


def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class JsonlLog:
    """Append one JSON object per line; on resume, lines past the resumed step are dropped.

    A truncated last line (the run was killed while writing it) is dropped on resume with a
    warning; an unreadable line before the last one raises naming the file and line.
    """

    def __init__(self, path: str | Path, *, resume_step: int | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if resume_step is None:
            self.path.write_text("")
        elif self.path.exists():
            keep = [r for r in read_jsonl(self.path, drop_truncated_last=True) if r.get("step", 0) <= resume_step]
            self.path.write_text("".join(json.dumps(r) + "\n" for r in keep))

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({k: _clean(v) for k, v in record.items()}) + "\n")


def read_jsonl(path: str | Path, *, drop_truncated_last: bool = False) -> list[dict]:
    """The records of a JSONL log. An unreadable line raises naming the file and line, except a
    last line with ``drop_truncated_last`` (a write cut short), which is dropped with a warning."""
    path = Path(path)
    lines = [(n, line) for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1) if line.strip()]
    out = []
    for i, (n, line) in enumerate(lines):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            if drop_truncated_last and i == len(lines) - 1:
                log.warning("%s: line %d is not valid JSON (a write cut short?), dropped: %s", path, n, exc)
                continue
            raise TwinsError(f"{path}: line {n} is not valid JSON: {exc}") from exc
        if not isinstance(rec, dict):
            raise TwinsError(f"{path}: line {n}: expected a JSON object, got {type(rec).__name__}")
        out.append(rec)
    return out


def plot_loss_curve(log_path: str | Path, png_path: str | Path) -> Path:
    """Plot every ``loss*`` field of a JSONL log against ``step`` (log scale when all positive)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [r for r in read_jsonl(log_path, drop_truncated_last=True) if "step" in r]
    keys = sorted({k for r in records for k in r if k.startswith("loss") and isinstance(r[k], (int, float))})
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    positive = True
    for k in keys:
        pts = [(r["step"], r[k]) for r in records if isinstance(r.get(k), (int, float))]
        if pts:
            xs, ys = zip(*pts)
            positive &= min(ys) > 0
            ax.plot(xs, ys, label=k, lw=1.5 if k == "loss" else 1.0)
    if keys and positive:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    if keys:
        ax.legend(fontsize=8)
    fig.tight_layout()
    png_path = Path(png_path)
    fig.savefig(png_path)
    plt.close(fig)
    return png_path
