"""``kittiodom estimators``: list the installed estimators and trajectory sources (built-ins and plugins).

Built-ins that wrap an optional package (``genz-icp``, ``small-gicp``, ``kiss-slam``) are listed
also when their package is missing, with the command that installs it.
"""

from __future__ import annotations

import argparse

HELP = ("list estimators (built-ins and plugins) with a one-line description, and how to install the missing "
        "optional ones; --verbose adds parameters")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--verbose", "-v", action="store_true",
                        help="also list each estimator's parameters with their defaults and valid ranges")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of text")


def describe(name: str, target: str, builtin: bool) -> dict:
    """Name, origin, kind, description and parameters of one estimator or trajectory source (or why it cannot load)."""
    from kittiodom.errors import KittiodomError
    from kittiodom.estimators.base import Estimator
    from kittiodom.estimators.registry import load, package_version

    entry: dict = {"name": name, "target": target, "origin": "built-in" if builtin else "plugin"}
    try:
        cls = load(name)
    except KittiodomError as exc:
        entry["error"] = str(exc)
        return entry
    except Exception as exc:  # a broken plugin must not break the listing
        entry["error"] = f"estimator {name!r} cannot be loaded from {target}: {exc}"
        return entry
    text = (cls.description or cls.__doc__ or "").strip()
    entry["description"] = text.splitlines()[0] if text else ""
    entry["kind"] = cls.kind
    if issubclass(cls, Estimator):
        entry["pairwise"] = cls.pairwise
    if cls.spec_param:
        entry["spec"] = f"{name}:{cls.spec_param.upper()}"
    if package := package_version(name):
        entry["package"] = package
    entry["parameters"] = {
        key: {"type": p.type, "default": p.default, "range": p.range, "optional": p.optional, "doc": p.doc}
        for key, p in cls.parameters().items()
    }
    return entry


def _kind_text(entry: dict) -> str:
    if entry["kind"] != "estimator":
        return entry["kind"]
    return "estimator, pairwise" if entry.get("pairwise") else "estimator, sequence pipeline (not pairwise)"


def run(args: argparse.Namespace) -> int:
    import json

    from kittiodom.estimators.registry import BUILTIN, OPTIONAL, available, not_installed
    from kittiodom.provenance import jsonable

    entries = [describe(name, target, name in BUILTIN or name in OPTIONAL) for name, target in available().items()]
    missing = [{"name": name, "target": OPTIONAL[name][0], "origin": "built-in", "installed": False, "install": command}
               for name, command in not_installed().items()]
    shipped = _shipped_specs()
    for e in entries:
        if e["name"] in ("deep", "deep+icp") and "error" not in e:
            e["pretrained"] = [f"{e['name']}:{spec}" for spec in shipped]
    if args.json:
        print(json.dumps(jsonable(entries + missing), indent=2))
        return 0
    width = max(len(e["name"]) for e in entries + missing) if entries or missing else 0
    for e in entries:
        origin = "" if e["origin"] == "built-in" else f"  [plugin: {e['target']}]"
        if "error" in e:
            print(f"{e['name']:<{width}}  (cannot load: {e['error']}){origin}")
            continue
        print(f"{e['name']:<{width}}  {e['description']}{origin}")
        if args.verbose:
            pad = " " * width
            print(f"{pad}  kind: {_kind_text(e)}" + (f"; spec: {e['spec']}" if "spec" in e else "")
                  + (f"; package: {e['package']}" if "package" in e else ""))
            for key, p in e["parameters"].items():
                valid = p["range"] + (" or none" if p["optional"] else "") if p["range"] else ("or none" if p["optional"] else "")
                line = f"{pad}    {key:<32} {p['type']:<30} default {p['default']!r:<20} {valid}"
                print(line.rstrip())
                if p["doc"]:
                    print(f"{pad}      {p['doc']}")
            if e.get("pretrained"):
                print(f"{pad}  shipped models: {', '.join(e['pretrained'])} (see kittiodom/data/pretrained/*/MODEL_CARD.md)")
    for e in missing:
        print(f"{e['name']:<{width}}  (not installed: {e['install']})")
    return 0


def _shipped_specs() -> list[str]:
    """``pretrained`` (the default shipped model) and ``pretrained:NAME`` for each other one."""
    from kittiodom.estimators.deep.pretrained import DEFAULT, PREFIX, available

    return [PREFIX if name == DEFAULT else f"{PREFIX}:{name}" for name in available()]
