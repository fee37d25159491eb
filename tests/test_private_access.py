"""No module reads another's private attribute, checked on the code itself.

A name with a leading underscore is private to the module that defines it (PEP 8's "internal
use": the module is the unit of privacy). A module may use ``self._x``, ``cls._x`` and
``obj._x`` for a ``_x`` it defines itself (classes of one module working as one mechanism, such
as the simulated clock and its tasks), never a ``_x`` that only another module or a third-party
package defines. What one module needs of another is a public name: an accessor, a property,
a function.

For every module of hil, devices and simulated_bus this walks the syntax tree, the way
tests/test_architecture.py walks the imports, and fails naming the file, the line and the name
for:

- an attribute ``obj._x`` (read or written) where ``obj`` is not ``self``, ``cls`` or
  ``super()``, and ``_x`` is defined nowhere in the module (no ``def _x``, ``class _x``,
  assignment to ``_x`` or to ``anything._x``, no ``__slots__`` entry);
- ``getattr``/``setattr``/``hasattr``/``delattr`` with a constant ``"_x"`` (the same read,
  spelt as a string);
- ``from m import _x`` of a project module.

Dunder names (``__init__``) are not private. The public API of ``collections.namedtuple``
(``_asdict``, ``_replace``, ``_fields``, ``_make``, ``_field_defaults``) is allowed: the
underscore there only keeps it apart from the field names. :data:`ALLOWED` holds the places
where a third-party private is truly needed, each with its reason; keep it to one place each.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "devices", "simulated_bus")

#: the public API of namedtuples, underscored only to keep clear of field names
NAMEDTUPLE_API = frozenset({"_asdict", "_replace", "_fields", "_make", "_field_defaults"})

#: (file, private name) -> why it is needed; the only exceptions
ALLOWED: dict[tuple[str, str], str] = {
    ("devices/bus.py", "_SocketCanDaemonBus__socket"):
        "python-can's socketcand client keeps its TCP socket private and reads the server's EOF "
        "as 'no frame'; the simulated rig peeks at the socket to see its bus server gone "
        "(devices.bus.python_can_socketcand_socket, the one place)",
}

_ATTR_FUNCS = frozenset({"getattr", "setattr", "hasattr", "delattr"})


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def own_names(tree: ast.AST) -> set[str]:
    """Every private name the module defines: functions, classes, assigned names, attributes
    it assigns on any object, ``__slots__`` entries."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, (ast.Store, ast.Del)):
            out.add(node.attr)
        elif isinstance(node, ast.arg):
            out.add(node.arg)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            out.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__slots__"
                                                  for t in node.targets):
            out.update(e.value for e in ast.walk(node.value)
                       if isinstance(e, ast.Constant) and isinstance(e.value, str))
    return {n for n in out if n.startswith("_")}


def _is_self(node: ast.expr) -> bool:
    if isinstance(node, ast.Name):
        return node.id in ("self", "cls")
    return isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "super"


def private_reads(source: str, project: frozenset[str] = frozenset(PACKAGES)) -> list[tuple[int, str, str]]:
    """(line, name, what) of every read of another module's private name in ``source``."""
    tree = ast.parse(source)
    own = own_names(tree)
    found: list[tuple[int, str, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr) and not _is_self(node.value):
            if node.attr not in own and node.attr not in NAMEDTUPLE_API:
                found.append((node.lineno, node.attr, f"{ast.unparse(node)}"))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _ATTR_FUNCS
              and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant)
              and isinstance(node.args[1].value, str) and _private(node.args[1].value)
              and not _is_self(node.args[0]) and node.args[1].value not in own):
            found.append((node.lineno, node.args[1].value, ast.unparse(node)))
        elif isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").split(".")[0] in project:
            found += [(node.lineno, a.name, f"from {node.module} import {a.name}") for a in node.names
                      if _private(a.name)]
    return found


def product_files() -> list[Path]:
    return [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]


def test_no_module_reads_another_modules_private_attribute():
    bad, used = [], set()
    for path in product_files():
        rel = path.relative_to(ROOT).as_posix()
        for line, name, what in private_reads(path.read_text(encoding="utf-8")):
            if (rel, name) in ALLOWED:
                used.add((rel, name))
                continue
            bad.append(f"{rel}:{line}: {what} reads {name}, private to another module or package: "
                       "give it a public accessor")
    assert not bad, "\n".join(bad)
    assert used == set(ALLOWED), f"allowed but no longer needed: {sorted(set(ALLOWED) - used)}"


def test_the_check_sees_what_it_should():
    src = '''
from devices.deviceset import _hidden
import can

class A:
    def __init__(self, other):
        self._mine = 1
        self.peer = other

    def f(self, b):
        x = b._mine                     # defined in this module: allowed
        y = self.peer._theirs           # another module's: flagged
        z = getattr(b, "_SocketCanDaemonBus__socket", None)   # flagged
        t = b.ledger._asdict()          # namedtuple API: allowed
        return super()._base(), x, y, z, t
'''
    names = [(n, w.split(" ")[0]) for _, n, w in private_reads(src)]
    assert [n for n, _ in names] == ["_hidden", "_theirs", "_SocketCanDaemonBus__socket"], names
