"""Draw docs/architecture.png: the layers of docs/architecture.md and the imports between them.

Run from the repository root: ``PYTHONPATH=tests:. python3 docs/architecture_diagram.py``.
The layers come from the table in docs/architecture.md and the imports from the code, both
read by tests/test_architecture.py (one reader for the test and the picture). The arrows are
the table's "imports from" entries, each labelled with the number of (module, imported
module) pairs along it; imports that skip layers (always downwards) are counted in the box.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)
from matplotlib.patches import FancyBboxPatch  # noqa: E402

from test_architecture import DOC, import_graph, layer_of, layers_from_doc  # noqa: E402

#: where each layer's box sits (x, y): lower layers below, siblings side by side
POSITIONS = {"cli": (2.0, 6.0), "train/eval": (0.7, 4.6), "deploy": (3.3, 4.6), "shared": (2.0, 3.2),
             "models": (0.7, 1.8), "data": (3.3, 1.8), "ops": (0.7, 0.6), "base": (2.0, -0.6)}
BOX_W, BOX_H = 2.0, 0.8


def layer_arrows() -> Counter:
    layers = layers_from_doc(DOC.read_text())
    counts: Counter = Counter()
    for module, targets in import_graph().items():
        for target in targets:
            src, dst = layer_of(module, layers), layer_of(target, layers)
            if src != dst:
                counts[(src, dst)] += 1
    return counts


def draw(out: Path) -> Path:
    layers = layers_from_doc(DOC.read_text())
    direct = {(layer.name, i) for layer in layers for i in layer.imports}
    fig, ax = plt.subplots(figsize=(9, 8.5))
    for layer in layers:
        x, y = POSITIONS[layer.name]
        ax.add_patch(FancyBboxPatch((x - BOX_W / 2, y - BOX_H / 2), BOX_W, BOX_H, boxstyle="round,pad=0.04",
                                    facecolor="#e8f0fb", edgecolor="#2b5797", linewidth=1.4, zorder=2))
        mods = ", ".join(m.removeprefix("twins_rt.") for m in layer.modules)
        ax.text(x, y + 0.2, layer.name, ha="center", va="center", fontsize=11, weight="bold", zorder=3)
        ax.text(x, y - 0.04, mods if len(mods) < 46 else mods[:44] + "...", ha="center", va="center",
                fontsize=6.5, zorder=3)
    arrows = layer_arrows()
    for (src, dst) in sorted(direct):
        (x0, y0), (x1, y1) = POSITIONS[src], POSITIONS[dst]
        ax.annotate("", xy=(x1, y1 + BOX_H / 2 + 0.04), xytext=(x0, y0 - BOX_H / 2 - 0.04),
                    arrowprops=dict(arrowstyle="-|>", color="#1f1f1f", lw=1.3, shrinkA=0, shrinkB=0), zorder=1)
        ax.text((x0 + x1) / 2 + 0.06, (y0 + y1) / 2, str(arrows.get((src, dst), 0)), fontsize=8, zorder=3)
    for layer in layers:
        further = [f"{dst} {n}" for (src, dst), n in sorted(arrows.items()) if src == layer.name
                   and (src, dst) not in direct]
        if further:
            x, y = POSITIONS[layer.name]
            ax.text(x, y - 0.25, "further down: " + ", ".join(further), ha="center", va="center",
                    fontsize=6.5, color="#606060", zorder=3)
    ax.set_xlim(-0.6, 4.6)
    ax.set_ylim(-1.2, 6.6)
    ax.axis("off")
    ax.set_title("twins_rt layers: a layer imports the layers below it (labels: module pairs)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(draw(Path(__file__).resolve().with_name("architecture.png")))
