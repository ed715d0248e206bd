"""``kittiodom estimators``: list the installed estimators (built-ins and ``kittiodom.estimators`` plugins)."""

from __future__ import annotations

import argparse

HELP = "list installed estimators (built-ins and plugins) with a one-line description; --verbose adds parameters"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--verbose", "-v", action="store_true", help="also list each estimator's parameters and defaults")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of text")


def describe(name: str, target: str, builtin: bool) -> dict:
    """Name, origin, description, input kind and parameters of one estimator (or why it cannot load)."""
    from kittiodom.errors import KittiodomError
    from kittiodom.estimators.registry import load

    entry = {"name": name, "target": target, "origin": "built-in" if builtin else "plugin"}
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
    entry["input"] = getattr(cls, "input_kind", "raw")
    if getattr(cls, "spec_param", None):
        entry["spec"] = f"{name}:{cls.spec_param.upper()}"
    params = {}
    for key, (typ, default) in cls.parameters().items():
        params[key] = {"type": _type_name(typ), "default": default}
    entry["parameters"] = params
    return entry


def _type_name(typ: object) -> str:
    import typing

    if typing.get_origin(typ) is typing.Literal:
        return "|".join(str(a) for a in typing.get_args(typ))
    return getattr(typ, "__name__", None) or str(typ).replace("typing.", "")


def run(args: argparse.Namespace) -> int:
    import json

    from kittiodom.estimators.base import jsonable
    from kittiodom.estimators.registry import BUILTIN, available

    entries = [describe(name, target, name in BUILTIN) for name, target in available().items()]
    if args.json:
        print(json.dumps(jsonable(entries), indent=2))
        return 0
    width = max(len(e["name"]) for e in entries) if entries else 0
    for e in entries:
        origin = "" if e["origin"] == "built-in" else f"  [plugin: {e['target']}]"
        if "error" in e:
            print(f"{e['name']:<{width}}  (cannot load: {e['error']}){origin}")
            continue
        print(f"{e['name']:<{width}}  {e['description']}{origin}")
        if args.verbose:
            print(f"{'':<{width}}  input: {e['input']}" + (f"; spec: {e['spec']}" if "spec" in e else ""))
            for key, p in e["parameters"].items():
                print(f"{'':<{width}}    {key:<28} {p['type']:<24} default {p['default']!r}")
    return 0
