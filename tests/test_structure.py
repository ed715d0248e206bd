"""The house has no import circle and no module reaches into another's private names.

The module graph holds every import of every module (function-local ones included, as in
``tests/test_layers.py``): ``A -> B`` when A imports module B, or a name of B that is not itself
a module. Imports between a package's ``__init__`` and the modules it holds are
not edges (a package may re-export its modules). A private name is one with a leading underscore (not a dunder such as
``__version__``): importing it from another module, or reading or writing it as an attribute of
an imported kittiodom module, is refused.
"""

from __future__ import annotations

import ast
import importlib.util
import shutil
from pathlib import Path

from test_layers import FOLDERS, ROOT


def _architecture():
    """scripts/architecture.py, the drawing of the house, loaded as a module."""
    spec = importlib.util.spec_from_file_location("architecture", ROOT / "scripts" / "architecture.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ARCHITECTURE = _architecture()


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _targets(tree: ast.AST, known: set[str]) -> tuple[list[tuple[int, str]], list[tuple[int, str, str]]]:
    """``(line, module)`` imported, and ``(line, module, name)`` of private names taken from them."""
    imported: list[tuple[int, str]] = []
    private: list[tuple[int, str, str]] = []
    aliases: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known:
                    imported.append((node.lineno, alias.name))
                    if alias.asname:
                        aliases[alias.asname] = alias.name
                    else:  # `import kittiodom.labels` binds `kittiodom`
                        aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module in known:
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                if full in known:
                    imported.append((node.lineno, full))
                    aliases[alias.asname or alias.name] = full
                else:
                    imported.append((node.lineno, node.module))
                    if _private(alias.name):
                        private.append((node.lineno, node.module, alias.name))
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            base = node.value
            dotted = []
            while isinstance(base, ast.Attribute):
                dotted.append(base.attr)
                base = base.value
            if isinstance(base, ast.Name) and base.id in aliases:
                target = ".".join([aliases[base.id], *reversed(dotted)])
                if target in known:
                    private.append((node.lineno, target, node.attr))
    return imported, private


def graph(root: Path) -> tuple[dict[str, set[str]], list[str]]:
    """The module graph under ``root`` and the private-name uses it holds (``file:line: …``)."""
    mods = ARCHITECTURE.modules(root)
    known = set(mods)
    edges: dict[str, set[str]] = {m: set() for m in mods}
    problems = []
    for name, path in mods.items():
        imported, private = _targets(ast.parse(path.read_text(), filename=str(path)), known)
        for _, target in imported:
            if target == name:
                continue
            # A package importing its own modules (re-exports), or a module importing its package's
            # ``__init__`` only for the names that it re-exports, is not an edge of the house.
            if target.startswith(name + ".") or name.startswith(target + "."):
                continue
            edges[name].add(target)
        for line, target, attr in private:
            if target != name:
                problems.append(f"{path.relative_to(root)}:{line}: uses the private name {attr} of {target}")
    return edges, problems


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    edges, _ = graph(ROOT)
    assert cycles(edges) == []


def test_no_module_uses_another_modules_private_names():
    _, problems = graph(ROOT)
    assert problems == []


def test_the_checks_catch_a_circle_and_a_private_name_in_a_copy(tmp_path):
    for folder in FOLDERS:
        shutil.copytree(ROOT / folder, tmp_path / folder, ignore=shutil.ignore_patterns("__pycache__"))
    labels = tmp_path / "kittiodom" / "labels.py"
    labels.write_text(labels.read_text() + "\n\ndef _bad():\n    from kittiodom.trajectory import Trajectory\n")
    trajectory = tmp_path / "kittiodom" / "trajectory.py"
    trajectory.write_text(trajectory.read_text() + "\n\ndef _worse():\n    import kittiodom.labels\n"
                          "    return kittiodom.labels._hidden\n")
    atomic = tmp_path / "kittiodom" / "atomic.py"
    atomic.write_text(atomic.read_text() + "\n\ndef _peek():\n    from kittiodom.parsing import _secret\n")
    edges, problems = graph(tmp_path)
    assert any({"kittiodom.labels", "kittiodom.trajectory"} <= set(c) for c in cycles(edges))
    assert any(p.startswith("kittiodom/trajectory.py") and "_hidden of kittiodom.labels" in p for p in problems)
    assert any(p.startswith("kittiodom/atomic.py") and "_secret of kittiodom.parsing" in p for p in problems)


def test_the_structure_drawing_has_no_circle():
    """The groups of docs/architecture.md's drawing (sub-packages, the core) import one way too."""
    drawn: dict[str, set[str]] = {}
    for a, b in ARCHITECTURE.edges(ARCHITECTURE.modules(ROOT)):
        drawn.setdefault(a, set()).add(b)
    assert cycles(drawn) == []
