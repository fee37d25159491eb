"""Every third-party module the product imports is declared in pyproject.toml.

A fresh machine installs only what ``pyproject.toml`` declares (``.ci/run`` makes a new
virtual environment every run), so an import that is installed here by hand but not
declared breaks the README's quick start. This walks every module of the product
(``hil``, ``devices``, ``simulated_bus``), collects the top-level names of all its
absolute imports, including those inside functions (a lazy import still has to be
installable), and checks each third-party one against the declared requirements.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("hil", "devices", "simulated_bus")
#: extras the product itself may not rely on (test tools)
TEST_ONLY_EXTRAS = ("test",)
#: import name -> distribution, for modules whose distribution is named otherwise and may not be installed
KNOWN_DISTRIBUTIONS = {"can": "python-can", "zenoh": "eclipse-zenoh", "foxglove": "foxglove-sdk",
                       "dask": "dask", "distributed": "distributed", "mcap": "mcap",
                       "websockets": "websockets", "playwright": "playwright", "serial": "pyserial"}


def normalise(name: str) -> str:
    """A distribution name in PEP 503 normal form."""
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_name(req: str) -> str:
    return normalise(re.split(r"[\s<>=!~;\[(]", req.strip(), maxsplit=1)[0])


def declared(pyproject: dict) -> tuple[set[str], set[str]]:
    """(distributions the product may import, distributions only the tests may import)."""
    proj = pyproject["project"]
    product = {requirement_name(r) for r in proj.get("dependencies", [])}
    test_only: set[str] = set()
    for extra, reqs in proj.get("optional-dependencies", {}).items():
        names = {requirement_name(r) for r in reqs}
        (test_only if extra in TEST_ONLY_EXTRAS else product).update(names)
    return product, test_only - product


def top_level_imports(source: str) -> set[str]:
    """Top-level module names of every absolute import in ``source`` (relative imports are own code)."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module.split(".")[0])
    return out


def distributions_of(module: str, installed: dict[str, list[str]]) -> set[str]:
    return {normalise(d) for d in installed.get(module, [])} | {normalise(KNOWN_DISTRIBUTIONS.get(module, module))}


def undeclared_imports(sources: dict[str, str], allowed: set[str],
                       installed: dict[str, list[str]]) -> dict[str, str]:
    """Third-party module -> first file importing it, for modules no allowed distribution provides."""
    out: dict[str, str] = {}
    for path, text in sorted(sources.items()):
        for mod in sorted(top_level_imports(text)):
            if mod in PRODUCT or mod in sys.stdlib_module_names:
                continue
            if not distributions_of(mod, installed) & allowed:
                out.setdefault(mod, path)
    return out


def product_sources() -> dict[str, str]:
    return {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8")
            for pkg in PRODUCT for p in sorted((ROOT / pkg).rglob("*.py"))}


def test_every_third_party_import_of_the_product_is_declared() -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    allowed, test_only = declared(pyproject)
    bad = undeclared_imports(product_sources(), allowed, packages_distributions())
    lines = [f"{mod} (imported in {path})" + (" is only in the test extra" if distributions_of(
        mod, packages_distributions()) & test_only else " is not declared in pyproject.toml")
        for mod, path in bad.items()]
    assert not lines, "third-party imports not declared as dependencies:\n" + "\n".join(lines)


def test_the_walk_sees_the_imports_the_product_has() -> None:
    """The walk is not vacuous: it finds the product's known third-party imports, lazy ones included."""
    found = set().union(*(top_level_imports(t) for t in product_sources().values()))
    assert {"can", "canopen", "numpy", "scipy", "zenoh", "matplotlib"} <= found


@pytest.mark.parametrize("source, allowed, expected", [
    ("import canopen\n", {"numpy"}, {"canopen"}),
    ("def f():\n    from canopen.pdo import Map\n", {"numpy"}, {"canopen"}),    # a lazy import counts
    ("import can.io\n", {"canopen"}, {"can"}),                                 # python-can, by its import name
    ("import can.io\nimport json\nfrom . import x\nimport hil.control.law\n", {"python-can"}, set()),
    ("import pytest\n", {"numpy"}, {"pytest"}),
])
def test_the_check_names_an_undeclared_module(source: str, allowed: set[str], expected: set[str]) -> None:
    assert set(undeclared_imports({"x.py": source}, allowed, {})) == expected


def test_a_test_only_dependency_does_not_count_for_the_product() -> None:
    product, test_only = declared({"project": {"dependencies": ["numpy>=2"],
                                               "optional-dependencies": {"test": ["pytest>=9"], "extra": ["mcap"]}}})
    assert product == {"numpy", "mcap"} and test_only == {"pytest"}
    assert undeclared_imports({"a.py": "import pytest\nimport mcap\n"}, product, {}) == {"pytest": "a.py"}
