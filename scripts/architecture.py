"""Generate the module diagram and table of docs/architecture.md from the code.

    python scripts/architecture.py           # rewrite the generated part of docs/architecture.md
    python scripts/architecture.py --check   # exit 1 if it is stale (run by the test suite)

The generated part lies between the markers ``<!-- generated:begin -->`` and
``<!-- generated:end -->``: a Mermaid graph of which module groups import which (every import,
function-local ones included) and a table of each module's first docstring line.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"
BEGIN, END = "<!-- generated:begin -->", "<!-- generated:end -->"
FOLDERS = {"kittiodom": "kittiodom", "estimators": "kittiodom.estimators", "eval": "kittiodom.eval"}
LAYER_OF_GROUP = {"core": "core", "sim": "core", "estimators": "estimators", "deep": "estimators", "eval": "eval",
                  "app": "app", "commands": "app", "report": "app"}
SUB_GROUPS = {"app": ("commands", "report"), "estimators": ("deep",)}
"""Sub-packages drawn as their own node."""


def modules(root: Path = ROOT) -> dict[str, Path]:
    """``{installed module name: file}`` of every module of the package."""
    out = {}
    for folder, package in FOLDERS.items():
        for path in sorted((root / folder).rglob("*.py")):
            rel = path.relative_to(root / folder).with_suffix("").parts
            if rel[-1] == "__init__":
                rel = rel[:-1]
            out[".".join([package, *rel])] = path
    return out


def group(name: str) -> str:
    """The diagram node of a module: a sub-package, or ``core`` for the core's own modules."""
    parts = name.split(".")
    if len(parts) >= 3 and parts[2] in SUB_GROUPS.get(parts[1], ()):
        return parts[2]
    if len(parts) >= 2 and parts[1] in ("estimators", "eval", "app", "sim"):
        return parts[1]
    if parts[-1] == "__main__":
        return "app"
    return "core"


def imports(path: Path) -> set[str]:
    """Every kittiodom module ``path`` imports, at any depth of the file."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return {n for n in found if n.split(".")[0] == "kittiodom"}


def edges(mods: dict[str, Path]) -> set[tuple[str, str]]:
    out = set()
    for name, path in mods.items():
        for target in imports(path):
            a, b = group(name), group(target)
            if a != b:
                out.add((a, b))
    return out


def summary(path: Path) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    first = doc.strip().split("\n\n")[0].replace("\n", " ").strip()
    return first.replace("|", "\\|")


def generate(root: Path = ROOT) -> str:
    mods = modules(root)
    lines = [BEGIN, "", "```mermaid", "flowchart BT"]
    for layer in ("core", "estimators", "eval", "app"):
        members = sorted({g for g in LAYER_OF_GROUP if LAYER_OF_GROUP[g] == layer and any(group(m) == g for m in mods)})
        lines.append(f"  subgraph {layer}_layer[{layer}]")
        lines += [f"    {g}" for g in members]
        lines.append("  end")
    lines += [f"  {a} --> {b}" for a, b in sorted(edges(mods))]
    lines += ["```", "", "An arrow `A --> B`: a module of A imports a module of B.", "",
              "| module | layer | what it holds |", "|---|---|---|"]
    for name, path in mods.items():
        layer = LAYER_OF_GROUP[group(name)]
        lines.append(f"| `{name}` | {layer} | {summary(path)} |")
    lines += ["", END]
    return "\n".join(lines)


def render(text: str, generated: str) -> str:
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{DOC}: the markers {BEGIN} / {END} are missing")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return head + generated + tail


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/architecture.md is stale")
    args = parser.parse_args(argv)
    text = DOC.read_text()
    new = render(text, generate())
    if args.check:
        if new != text:
            print(f"{DOC} is stale: run python scripts/architecture.py", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(new)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
