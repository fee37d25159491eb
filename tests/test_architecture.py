"""The dependency rule of docs/architecture.md, checked on the code's own imports.

    hil.core is the bottom: it imports nothing of the project; hil.link (Zenoh, the MRU's
    input) stands on it; devices and hil.control (the law) import only hil.core; hil.gateway
    (the loop, MRU, the gateway process, hil run) and simulated_bus (the rig)
    both stand on devices and the bottom and never import each other; hil.tools (the commands
    and offline tools) is the only layer that joins them. No module imports itself back
    through others: the graph has no cycle, lazy imports inside functions included.

Every ``import`` and ``from ... import`` statement of every module of hil, devices and
simulated_bus counts, wherever it stands in the file (a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "devices", "simulated_bus")
EVERYTHING = frozenset({"hil", "hil.core", "hil.link", "hil.control", "hil.gateway", "devices", "simulated_bus",
                        "hil.tools"})

#: layer -> the layers its modules may import (a module may always import its own layer and the
#: bare ``hil`` package, which holds only ``__version__``)
ALLOWED: dict[str, frozenset[str]] = {
    "hil.core": frozenset(),
    "hil.link": frozenset({"hil.core"}),
    "devices": frozenset({"hil.core"}),
    "hil.control": frozenset({"hil.core"}),
    "hil.gateway": frozenset({"hil.core", "hil.control", "hil.link", "devices"}),
    "simulated_bus": frozenset({"hil.core", "hil.link", "devices"}),
    "hil.tools": EVERYTHING,
    "hil": frozenset({"hil.tools"}),          # hil/__main__.py: python -m hil -> hil.tools.cli
}


def layer_of(module: str) -> str:
    """The layer of a dotted module name: the longest key of :data:`ALLOWED` that prefixes it."""
    best = ""
    for name in ALLOWED:
        if (module == name or module.startswith(name + ".")) and len(name) > len(best):
            best = name
    if not best:
        raise KeyError(f"{module}: in no layer of the dependency rule")
    return best


def product_modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the product's packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports_of(module: str, source: str, known: dict[str, Path]) -> list[tuple[int, str]]:
    """(line, imported project module) for every import in ``source``, lazy ones included.

    ``from pkg import name`` counts as importing ``pkg.name`` when that is a module, else ``pkg``;
    relative imports are resolved against ``module``. Third-party imports are left out."""
    is_pkg = module in known and known[module].name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = here[:len(here) - (node.level - 1)] if node.level > 1 else here
                base = ".".join([*up, base] if base else up)
            for a in node.names:
                full = f"{base}.{a.name}"
                found.append((node.lineno, full if full in known else base))
    return [(line, m) for line, m in found if m.split(".")[0] in PACKAGES]


def violations(edges: list[tuple[str, int, str]]) -> list[str]:
    """Each edge (importer, line, imported) that breaks :data:`ALLOWED`, as a readable line."""
    bad = []
    for src, line, dst in edges:
        a, b = layer_of(src), layer_of(dst)
        if b == a or dst == "hil" or b in ALLOWED[a]:
            continue
        bad.append(f"{src}:{line} imports {dst}: {a} may import only {sorted(ALLOWED[a]) or 'nothing'} of the project")
    return bad


def cycles(edges: list[tuple[str, int, str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    graph: dict[str, set[str]] = {}
    for src, _line, dst in edges:
        if src != dst:
            graph.setdefault(src, set()).add(dst)
            graph.setdefault(dst, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def project_edges() -> list[tuple[str, int, str]]:
    mods = product_modules()
    edges = []
    for name, path in mods.items():
        for line, dst in imports_of(name, path.read_text(encoding="utf-8"), mods):
            edges.append((name, line, dst))
    return edges


# --------------------------------------------------------------------------- the rule itself
def test_every_product_module_is_in_a_layer():
    unplaced = []
    for name in product_modules():
        try:
            layer_of(name)
        except KeyError:
            unplaced.append(name)
    assert not unplaced, f"modules in no layer of the rule: {unplaced}"
    with pytest.raises(KeyError):
        layer_of("bench.soak")  # outside the product's packages: in no layer


def test_the_product_keeps_the_dependency_rule():
    bad = violations(project_edges())
    assert not bad, "imports that break the rule of docs/architecture.md:\n  " + "\n  ".join(bad)


def test_the_product_has_no_import_cycle():
    found = cycles(project_edges())
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_gateway_and_simulator_never_import_each_other():
    for src, line, dst in project_edges():
        pair = {layer_of(src), layer_of(dst)}
        assert pair != {"hil.gateway", "simulated_bus"}, f"{src}:{line} imports {dst}"


# --------------------------------------------------------------------------- the checker can fail
@pytest.mark.parametrize("src, source, dst_layer", [
    ("simulated_bus.rig", "from hil.gateway.loop import ControlLoop\n", "hil.gateway"),
    ("simulated_bus.rig", "def f():\n    import hil.tools.sim\n", "hil.tools"),
    ("hil.gateway.loop", "from simulated_bus import rig\n", "simulated_bus"),
    ("devices.config", "from hil.control.law import ToolPointLaw\n", "hil.control"),
    ("hil.core.params", "from hil.gateway.mru import MruFilter\n", "hil.gateway"),
    ("hil.control.law", "from devices import config\n", "devices"),
])
def test_a_forbidden_import_is_reported_with_its_line(src, source, dst_layer):
    mods = product_modules()
    edges = [(src, line, dst) for line, dst in imports_of(src, source, mods)]
    bad = violations(edges)
    assert len(bad) == 1 and bad[0].startswith(f"{src}:") and dst_layer in bad[0].split(" imports ")[1]


def test_an_allowed_import_is_not_reported():
    mods = product_modules()
    source = "from hil.core.params import Config\nfrom devices.config import RigConfig\nimport numpy\n"
    edges = [("simulated_bus.rig", line, dst) for line, dst in imports_of("simulated_bus.rig", source, mods)]
    assert [dst for _src, _line, dst in edges] == ["hil.core.params", "devices.config"]
    assert violations(edges) == []


def test_a_cycle_is_found_and_named():
    edges = [("a.x", 1, "a.y"), ("a.y", 3, "a.z"), ("a.z", 2, "a.x"), ("a.z", 4, "a.w")]
    assert cycles(edges) == [["a.x", "a.y", "a.z"]]
    assert cycles([("a.x", 1, "a.y"), ("a.y", 1, "a.w")]) == []


def test_relative_imports_are_resolved():
    mods = product_modules()
    got = imports_of("hil.tools.dashboard.server", "from .hub import DashboardHub\nfrom ..demo import x\n", mods)
    assert [m for _l, m in got] == ["hil.tools.dashboard.hub", "hil.tools.demo"]
