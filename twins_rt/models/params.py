"""Parameter tables (library side of ``twins-rt params``); models are built on the meta device."""

from __future__ import annotations

from twins_rt.models import PAPER_PARAMS_M, count_model_parameters


def params_table(backbones: list[str], *, geometry: str = "stereo", parsing: str = "semantic", num_classes: int = 19,
                 cta_stages: int = 4, parts: bool = False) -> str:
    """Markdown table: total, backbone, the rest, the paper's total and the difference (M)."""
    rows = ["| backbone | total (M) | ConvNeXt (M) | rest (M) | paper (M) | paper - ours (M) | off by |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    details = []
    for name in backbones:
        counts = count_model_parameters(name, geometry=geometry, parsing=parsing, num_classes=num_classes,
                                        cta_stages=cta_stages)
        total, enc = counts["total"] / 1e6, counts["encoder"] / 1e6
        paper = PAPER_PARAMS_M.get(name)
        diff = f"{paper - total:+.2f}" if paper is not None else "-"
        rel = f"{abs(paper - total) / paper:.1%}" if paper is not None else "-"
        rows.append(f"| {name} | {total:.2f} | {enc:.2f} | {total - enc:.2f} | "
                    f"{paper if paper is not None else '-'} | {diff} | {rel} |")
        if parts:
            details.append(f"{name}: " + ", ".join(f"{k} {v / 1e6:.2f}" for k, v in counts.items() if k != "total"))
    head = f"TwInS parameters ({geometry} + {parsing}, {num_classes} classes, adapter on {cta_stages} stages)\n\n"
    return head + "\n".join(rows) + "\n" + ("\n" + "\n".join(details) + "\n" if details else "")
