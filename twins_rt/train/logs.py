"""JSONL training logs and the loss-curve picture."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

from twins_rt._files import write_text_atomic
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
        try:
            if resume_step is None:
                write_text_atomic(self.path, "")
            elif self.path.exists():
                keep = [r for r in read_jsonl(self.path, drop_truncated_last=True) if r.get("step", 0) <= resume_step]
                # whole or not at all: a full disk must not cut the resumed run's history short
                write_text_atomic(self.path, "".join(json.dumps(r) + "\n" for r in keep))
        except OSError as exc:
            raise OSError(exc.errno, f"train log {self.path}: {exc.strerror or exc}") from exc

    def write(self, record: dict) -> None:
        try:
            with self.path.open("a") as f:
                f.write(json.dumps({k: _clean(v) for k, v in record.items()}) + "\n")
        except OSError as exc:  # e.g. a full disk: the message names the log
            raise OSError(exc.errno, f"train log {self.path}: {exc.strerror or exc}") from exc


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


#: what each logged loss term is, for the loss curve's legend (unknown ``loss*`` keys keep their name)
LOSS_LABELS = {
    "loss": "total (weighted sum)",
    "loss_geometry": "geometry (disparity / flow)",
    "loss_nll": "uncertainty NLL",
    "loss_kl": "uncertainty KL",
    "loss_parsing": "parsing (segmentation)",
    "loss_ce": "parsing: class CE",
    "loss_mask": "parsing: mask BCE",
    "loss_dice": "parsing: mask Dice",
}


def plot_loss_curve(log_path: str | Path, png_path: str | Path) -> Path:
    """Plot every ``loss*`` field of a JSONL log against ``step`` (log scale when all positive).

    Decision (readability): the total is drawn thick and black, the terms thinner in distinct
    colours and line styles; the legend sits outside the axes on the right (it never hides a
    curve), names what each term is (:data:`LOSS_LABELS`) and its last value, at a size that
    reads at the picture's own resolution. Written whole (temporary name, then rename)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twins_rt._files import write_bytes_atomic

    records = [r for r in read_jsonl(log_path, drop_truncated_last=True) if "step" in r]
    keys = sorted({k for r in records for k in r if k.startswith("loss") and isinstance(r[k], (int, float))},
                  key=lambda k: (k != "loss", k))
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
    positive = True
    styles = ("-", "--", "-.", ":")
    for i, k in enumerate(keys):
        pts = [(r["step"], r[k]) for r in records if isinstance(r.get(k), (int, float)) and math.isfinite(r[k])]
        if pts:
            xs, ys = zip(*pts)
            positive &= min(ys) > 0
            label = f"{LOSS_LABELS.get(k, k)}: {ys[-1]:.3g}"
            if k == "loss":
                ax.plot(xs, ys, label=label, color="black", lw=2.4, zorder=3)
            else:
                ax.plot(xs, ys, label=label, lw=1.4, ls=styles[i % len(styles)], color=f"C{i % 10}")
    if keys and positive:
        ax.set_yscale("log")
    ax.set_xlabel("step", fontsize=11)
    ax.set_ylabel("loss" + (" (log scale)" if keys and positive else ""), fontsize=11)
    ax.set_title(f"training loss, {len(records)} logged step(s)", fontsize=12)
    ax.tick_params(labelsize=10)
    ax.grid(alpha=0.3, which="both")
    if keys:
        ax.legend(fontsize=10, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                  title="term: last value", title_fontsize=10, frameon=True)
    fig.tight_layout()
    png_path = Path(png_path)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return write_bytes_atomic(png_path, buf.getvalue())
