"""The package's layers (docs/architecture.md), checked on the imports the code really has.

Every ``twins_rt`` module's imports are read with ``ast`` (every import statement, at
module level or inside a function: the rule docs/architecture.md states), and the layers
come from the table in docs/architecture.md, so the document and the test cannot drift
apart. Asserted: every module sits in exactly one layer; no import circle; no arrow from a
layer to one it may not import.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "twins_rt"
DOC = REPO / "docs" / "architecture.md"

#: import circles accepted (none)
ALLOWED_CIRCLES: list[frozenset[str]] = []  # none: every import circle is a failure


@dataclass(frozen=True)
class Layer:
    name: str
    modules: tuple[str, ...]  # module or package names (a package stands for its modules)
    imports: tuple[str, ...]  # the layers it imports directly


# ----------------------------------------------------------------------------- reading
def module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_modules(package: Path = PACKAGE) -> dict[str, Path]:
    return {module_name(p, package): p for p in sorted(package.rglob("*.py"))}


def _target(node: ast.ImportFrom, importer: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(source: str, importer: str, known: Iterable[str], *, is_package: bool = False) -> set[str]:
    """The ``twins_rt`` modules ``source`` (module ``importer``) imports, wherever the statement sits.

    ``from a.b import c``: ``a.b.c`` when that is a module in ``known``, else ``a.b``."""
    known = set(known)
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _target(node, importer, is_package)
            out.update(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names)
    return {m for m in out if m == "twins_rt" or m.startswith("twins_rt.")} - {importer}


def import_graph(package: Path = PACKAGE) -> dict[str, set[str]]:
    mods = package_modules(package)
    return {m: imports_of(p.read_text(), m, mods, is_package=p.name == "__init__.py") for m, p in mods.items()}


def layers_from_doc(text: str) -> list[Layer]:
    """The table between ``<!-- layers: begin -->`` and ``<!-- layers: end -->``."""
    m = re.search(r"<!-- layers: begin -->(.*?)<!-- layers: end -->", text, re.S)
    assert m, "docs/architecture.md: no layers table (<!-- layers: begin --> ... <!-- layers: end -->)"
    layers = []
    for row in m.group(1).strip().splitlines()[2:]:  # after the header and the |---| line
        name, modules, imports = (c.strip() for c in row.strip().strip("|").split("|"))
        layers.append(Layer(name, tuple(re.findall(r"`([\w.]+)`", modules)),
                            tuple(s.strip() for s in imports.split(",") if s.strip())))
    return layers


def layer_of(module: str, layers: list[Layer]) -> str | None:
    """The layer holding ``module``: the longest listed name equal to it or a package above it
    (``twins_rt`` itself stands for the package module only, not for everything in it)."""
    best, length = None, -1
    for layer in layers:
        for name in layer.modules:
            inside = module == name or (name != "twins_rt" and module.startswith(name + "."))
            if inside and len(name) > length:
                best, length = layer.name, len(name)
    return best


def reachable(layers: list[Layer]) -> dict[str, set[str]]:
    """Layer -> itself and every layer it may import (its third column, followed down)."""
    direct = {layer.name: set(layer.imports) for layer in layers}
    out = {}
    for name in direct:
        seen, todo = {name}, list(direct[name])
        while todo:
            nxt = todo.pop()
            if nxt not in seen:
                seen.add(nxt)
                todo.extend(direct.get(nxt, ()))
        out[name] = seen
    return out


def circles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def upward_arrows(graph: dict[str, set[str]], layers: list[Layer]) -> list[str]:
    allowed = reachable(layers)
    bad = []
    for importer, targets in sorted(graph.items()):
        src = layer_of(importer, layers)
        for target in sorted(targets):
            dst = layer_of(target, layers)
            if src and dst and dst not in allowed[src]:
                bad.append(f"{importer} ({src}) -> {target} ({dst})")
    return bad


# ----------------------------------------------------------------------------- the package
@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


@pytest.fixture(scope="module")
def layers() -> list[Layer]:
    return layers_from_doc(DOC.read_text())


def test_the_doc_names_layers_that_exist_and_import_only_listed_layers(layers):
    names = [layer.name for layer in layers]
    assert len(names) == len(set(names)) and len(names) >= 6, names
    assert all(i in names for layer in layers for i in layer.imports), [layer.imports for layer in layers]
    listed = [m for layer in layers for m in layer.modules]
    assert len(listed) == len(set(listed)), listed
    mods = package_modules()
    assert not [m for m in listed if m not in mods], "docs/architecture.md lists modules that do not exist"


def test_every_module_sits_in_a_layer(graph, layers):
    assert not [m for m in graph if layer_of(m, layers) is None], "place these in docs/architecture.md's table"


def test_no_import_circle(graph):
    found = circles(graph)
    assert [sorted(c) for c in found if c not in ALLOWED_CIRCLES] == []


def test_no_arrow_from_a_lower_layer_to_a_higher_one(graph, layers):
    assert upward_arrows(graph, layers) == []


def test_the_circles_this_renovation_removed_stay_removed(graph):
    """Checkpoint reading lives in _state alone; deploy reaches padding and pictures without eval."""
    assert "twins_rt.train.checkpoint" not in graph["twins_rt._state"]
    assert graph["twins_rt._state"] <= {"twins_rt.errors"}
    from_deploy = {t for m, ts in graph.items() if m.startswith("twins_rt.deploy.") for t in ts}
    assert "twins_rt.imaging" in from_deploy and not any(t.startswith("twins_rt.eval") for t in from_deploy)


# ----------------------------------------------------------------------------- the checks themselves
def test_reader_sees_deferred_and_relative_imports():
    known = {"twins_rt", "twins_rt.a", "twins_rt.a.b", "twins_rt.a.c", "twins_rt.d"}
    src = ("import os\nfrom . import c\nfrom .b import thing\n"
           "def f():\n    from twins_rt.d import name\n    import twins_rt.a\n")
    assert imports_of(src, "twins_rt.a.x", known) == {"twins_rt.a.c", "twins_rt.a.b", "twins_rt.d", "twins_rt.a"}
    assert imports_of("from .. import d", "twins_rt.a", known, is_package=True) == {"twins_rt.d"}


def test_checks_catch_a_circle_and_an_upward_arrow():
    toy = [Layer("low", ("twins_rt.low",), ()), Layer("high", ("twins_rt.high", "twins_rt"), ("low",))]
    graph = {"twins_rt.low.a": {"twins_rt.high.b"}, "twins_rt.high.b": {"twins_rt.low.a"}, "twins_rt": set()}
    assert circles(graph) == [frozenset({"twins_rt.low.a", "twins_rt.high.b"})]
    assert upward_arrows(graph, toy) == ["twins_rt.low.a (low) -> twins_rt.high.b (high)"]
    assert layer_of("twins_rt.highway", toy) is None and layer_of("twins_rt", toy) == "high"
