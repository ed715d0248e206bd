"""The house is one-way: core ← {kittiodom.estimators, kittiodom.eval} ← kittiodom.app.

Every import of every module is checked, function-local ones and ``importlib.import_module``
calls with a literal name included. The old top-level names ``estimators`` and ``eval`` are
never imported: they are folders of the repository, installed as ``kittiodom.estimators`` and
``kittiodom.eval``. And the report reads what the producers publish through their readers: none
of its modules names a producer's file (:func:`format_copies`).
"""

from __future__ import annotations

import ast
import re
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

LAYERS = {"core": 0, "estimators": 1, "eval": 1, "app": 2}
"""A module may import its own layer and lower ones; the two middle layers not each other."""

FOLDERS = {"kittiodom": "kittiodom", "estimators": "kittiodom.estimators", "eval": "kittiodom.eval"}


def module_layer(name: str) -> str | None:
    """The layer of the installed module ``name`` (``None`` outside kittiodom)."""
    parts = name.split(".")
    if parts[0] != "kittiodom":
        return None
    if len(parts) > 1 and parts[1] in ("estimators", "eval", "app"):
        return parts[1]
    return "core"


def file_layer(path: Path, root: Path) -> str:
    rel = path.relative_to(root).parts
    if rel[0] == "kittiodom":  # `python -m kittiodom` (__main__.py) is the command line too
        return "app" if len(rel) > 1 and (rel[1] == "app" or rel[1] == "__main__.py") else "core"
    return rel[0]


def imported_names(tree: ast.AST) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``tree``, at any depth."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            out += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], (ast.Constant, ast.JoinedStr))):
            arg = node.args[0]
            text = arg.value if isinstance(arg, ast.Constant) else "".join(
                v.value for v in arg.values if isinstance(v, ast.Constant))
            if isinstance(text, str):
                out.append((node.lineno, text.rstrip(".")))
    return out


def layer_violations(root: Path) -> list[str]:
    """Every import in the package folders under ``root`` that goes against the layers."""
    problems = []
    for folder in FOLDERS:
        for path in sorted((root / folder).rglob("*.py")):
            layer = file_layer(path, root)
            tree = ast.parse(path.read_text(), filename=str(path))
            for line, name in imported_names(tree):
                where = f"{path.relative_to(root)}:{line}"
                top = name.split(".")[0]
                if top in ("estimators", "eval"):
                    problems.append(f"{where}: imports the repository folder {name!r}; use kittiodom.{name}")
                    continue
                target = module_layer(name)
                if target is None or target == layer:
                    continue
                if LAYERS[target] > LAYERS[layer] or (LAYERS[target] == LAYERS[layer] == 1):
                    problems.append(f"{where}: the {layer} layer imports {name} ({target} layer)")
    return problems


def test_no_module_imports_an_upper_or_sibling_layer():
    assert layer_violations(ROOT) == []


def test_the_check_catches_a_function_local_import_in_a_copy(tmp_path):
    for folder in FOLDERS:
        shutil.copytree(ROOT / folder, tmp_path / folder, ignore=shutil.ignore_patterns("__pycache__"))
    assert layer_violations(tmp_path) == []
    core = tmp_path / "kittiodom" / "labels.py"
    core.write_text(core.read_text() + "\n\ndef _bad():\n    from kittiodom.eval.metrics import evaluate_sequence\n")
    sibling = tmp_path / "estimators" / "baselines.py"
    sibling.write_text(sibling.read_text() + "\n\ndef _bad():\n    import kittiodom.eval.drift\n")
    upward = tmp_path / "eval" / "ate.py"
    upward.write_text(upward.read_text() + "\nimport importlib\n_m = importlib.import_module('kittiodom.app.cli')\n")
    old = tmp_path / "kittiodom" / "trajectory.py"
    old.write_text(old.read_text() + "\n\ndef _bad():\n    from estimators.base import Estimator\n")
    found = layer_violations(tmp_path)
    assert any(p.startswith("kittiodom/labels.py") and "core layer imports kittiodom.eval" in p for p in found)
    assert any(p.startswith("estimators/baselines.py") and "estimators layer imports kittiodom.eval" in p for p in found)
    assert any(p.startswith("eval/ate.py") and "kittiodom.app.cli" in p for p in found)
    assert any(p.startswith("kittiodom/trajectory.py") and "repository folder" in p for p in found)
    assert len({p.split(":")[0] for p in found}) == 4


def test_every_package_folder_is_installed():
    """pyproject's explicit package list names every folder that holds an __init__.py."""
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(project["packages"])
    found = set()
    for folder, name in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join([name, *rel]))
    assert found | {"kittiodom.data", "kittiodom.data.pretrained"} == listed  # package data, no code
    assert project["package-dir"] == {"kittiodom": "kittiodom", "kittiodom.estimators": "estimators",
                                      "kittiodom.eval": "eval"}


# --- the report reads what the producers publish -------------------------------------------------

REPORT = Path("kittiodom/app/report")
"""The package that reads other commands' outputs, only through the producers' readers
(``kittiodom.eval.results``, ``kittiodom.estimators.deep.runfolder``, ``kittiodom.shards``)."""

PRODUCER_NAMES = re.compile(
    r"(?<![\w.-])(run\.json|metrics\.json|metrics\.csv|comparison\.json|comparison\.csv|temporal\.json"
    r"|best\.pt|last\.pt|manifest\.json|index\.h5|simulation\.json|iter_|gt/)"
    r"|_(drift|drift_length|drift_speed|errors|timings)\.csv"
)
"""File and folder names the producers write: evaluate, train, train-temporal, prepare, simulate."""


def _docstrings(tree: ast.AST) -> set[int]:
    """Ids of the docstring nodes: a body's first string, and the string after an assignment."""
    out = set()
    for body in (n.body for n in ast.walk(tree) if isinstance(getattr(n, "body", None), list)):
        for i, node in enumerate(body):
            after = i == 0 or isinstance(body[i - 1], (ast.Assign, ast.AnnAssign))
            if after and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
                out.add(id(node.value))
    return out


def format_copies(root: Path) -> list[str]:
    """Every string literal of a consumer (docstrings aside; f-string parts included) that names
    a producer's file or folder: it would be a copy of that format."""
    problems = []
    for path in sorted((root / REPORT).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        docs = _docstrings(tree)
        strings = [n for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)]
        for node in strings:
            m = None if id(node) in docs else PRODUCER_NAMES.search(node.value)
            if m:
                problems.append(f"{path.relative_to(root)}:{node.lineno}: names {m.group(0)!r}; "
                                "read it through its producer's reader")
    return problems


def test_the_report_names_no_producer_file():
    assert format_copies(ROOT) == []


def test_the_check_catches_a_copy_of_a_format(tmp_path):
    copy = shutil.copytree(ROOT / REPORT, tmp_path / REPORT, ignore=shutil.ignore_patterns("__pycache__"))
    assert format_copies(tmp_path) == []
    bad = {"training.py": '\n\ndef _bad(run_dir, k):\n    """Reads iter_K/best.pt."""\n'
                          '    return run_dir / f"iter_{k}" / "best.pt", run_dir / "run.json"\n',
           "plots.py": '\n_ERRORS = "{seq}_errors.csv"\n"""An attribute docstring may say metrics.json."""\n'}
    for name, text in bad.items():
        (copy / name).write_text((copy / name).read_text() + text)
    found = format_copies(tmp_path)
    assert sorted(p.split("names ")[1].split(";")[0] for p in found) == ["'_errors.csv'", "'best.pt'", "'iter_'",
                                                                         "'run.json'"]
    assert all(p.startswith(("kittiodom/app/report/training.py", "kittiodom/app/report/plots.py")) for p in found)
