"""What models there are (library side of ``twins-rt models``), like ``timm.list_models``.

A TwInS model is a backbone (a timm ConvNeXt) x a geometry task (``stereo`` | ``flow``) x a
parsing task (``semantic`` | ``instance``): ``create_model(backbone, geometry=..., parsing=...)``.
Parameter counts come from :func:`twins_rt.models.count_model_parameters` (built on the
``meta`` device: no memory, no weights, no forward).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from twins_rt.models.config import ALL_BACKBONES, BACKBONES, GEOMETRIES, PAPER_PARAMS_M, PARSINGS


def list_models() -> list[str]:
    """Backbone names ``create_model`` accepts: the paper's four, then timm's small ConvNeXts."""
    return list(ALL_BACKBONES)


def variants() -> list[tuple[str, str]]:
    """``(geometry, parsing)`` pairs every backbone can be built with."""
    return [(g, p) for g in GEOMETRIES for p in PARSINGS]


@dataclass(frozen=True)
class BackboneInfo:
    name: str
    timm_name: str
    channels: tuple[int, ...]
    depths: tuple[int, ...]
    in_paper: bool
    paper_params_m: float | None
    #: ``"<geometry>-<parsing>"`` -> total parameters (empty when counts were not asked for)
    params: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def describe_models(backbones: list[str] | None = None, *, num_classes: int = 19,
                    count: bool = True) -> list[BackboneInfo]:
    """One :class:`BackboneInfo` per backbone (default: all), with parameter counts per variant if ``count``."""
    from twins_rt.models import count_model_parameters

    names = list(ALL_BACKBONES) if backbones is None else list(backbones)
    unknown = [b for b in names if b not in ALL_BACKBONES]
    if unknown:
        raise ValueError(f"backbones: unknown backbone(s) {unknown}; expected names from {list(ALL_BACKBONES)}")
    out = []
    for name in names:
        timm_name, channels, depths = ALL_BACKBONES[name]
        params = {}
        if count:
            for g, p in variants():
                params[f"{g}-{p}"] = count_model_parameters(name, geometry=g, parsing=p,
                                                            num_classes=num_classes)["total"]
        out.append(BackboneInfo(name=name, timm_name=timm_name, channels=tuple(channels), depths=tuple(depths),
                                in_paper=name in BACKBONES, paper_params_m=PAPER_PARAMS_M.get(name), params=params))
    return out


def models_table(infos: list[BackboneInfo], *, num_classes: int = 19) -> str:
    """Markdown table: backbone, timm model, stage channels / blocks, parameters (M) per variant."""
    keys = [f"{g}-{p}" for g, p in variants()]
    counted = any(i.params for i in infos)
    head = ["backbone", "timm model", "channels", "blocks", "paper (M)"] + ([f"{k} (M)" for k in keys] if counted else [])
    rows = ["| " + " | ".join(head) + " |", "|" + "|".join("---" if i < 2 else "---:" for i in range(len(head))) + "|"]
    for i in infos:
        cells = [i.name + ("" if i.in_paper else " *"), i.timm_name, "/".join(map(str, i.channels)),
                 "/".join(map(str, i.depths)), f"{i.paper_params_m}" if i.paper_params_m is not None else "-"]
        if counted:
            cells += [f"{i.params[k] / 1e6:.2f}" if k in i.params else "-" for k in keys]
        rows.append("| " + " | ".join(cells) + " |")
    notes = ["", "* not in the paper: timm's small ConvNeXts, for tests and CPU runs.",
             f"variants (geometry-parsing): {', '.join(keys)}; parameters with {num_classes} classes, counted on "
             "the meta device;", "build one with create_model(BACKBONE, geometry=..., parsing=...) or "
             "`twins-rt train --backbone B --geometry G --parsing P`."]
    return "\n".join(rows + notes) + "\n"


__all__ = ["list_models", "variants", "BackboneInfo", "describe_models", "models_table"]
