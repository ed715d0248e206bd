"""Figures quoted from the literature, shipped with the package (``kittiodom/data/literature.json``)."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from kittiodom.errors import InputError
from kittiodom.eval.results import read_json

SETS = {"paper": "literature.json"}


@dataclass
class QuotedMethod:
    label: str
    source: str
    values: dict[str, tuple[float, float]]
    """``{sequence: (t_rel_pct, r_rel_deg_per_100m)}``."""


@dataclass
class Literature:
    name: str
    title: str
    citation: str
    note: str
    methods: list[QuotedMethod]


def data_path(filename: str) -> Path:
    return Path(str(resources.files("kittiodom") / "data" / filename))


def load_literature(name: str) -> Literature:
    """The quoted figures called ``name`` (``paper``: Table 3 of the seed paper), or read from a
    JSON file of the same schema (``kittiodom/data/README.md``)."""
    if name in SETS:
        path = data_path(SETS[name])
    elif name.endswith(".json") or Path(name).is_file():
        path = Path(name)
    else:
        raise InputError(f"unknown literature set {name!r}; available: {', '.join(sorted(SETS))}, or a JSON file")
    doc = read_json(path)
    try:
        methods = [
            QuotedMethod(
                label=m["label"],
                source=m["source"],
                values={s: (float(v[0]), float(v[1])) for s, v in m["values"].items()},
            )
            for m in doc["methods"]
        ]
        return Literature(
            name=name,
            title=doc["title"],
            citation=doc["source"]["citation"],
            note=doc["source"].get("note", ""),
            methods=methods,
        )
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        raise InputError(f"malformed literature file: {exc}", path) from None
