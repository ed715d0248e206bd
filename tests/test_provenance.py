"""``kittiodom.provenance`` and the output-folder ownership of ``kittiodom.atomic``: the one JSON
conversion (the bytes ``write_json`` wrote before it existed), the hashes (the digests earlier
versions wrote), the command line, and ``claim_output_dir``, which only a marker convinces."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from kittiodom.atomic import OUTPUT_MARKER, claim_output_dir, mark_output_dir, output_kind, write_json
from kittiodom.errors import InputError
from kittiodom.provenance import (
    command_line,
    current_command,
    invoked_as_kittiodom,
    jsonable,
    package_versions,
    sha256_file,
    sha256_json,
)


def _old_write_json_text(obj) -> str:
    """What ``kittiodom.atomic.write_json`` wrote before :func:`jsonable`: a JSON round trip with numpy
    values converted, then NaN and infinities as null (kept here as the reference)."""

    def default(value):
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, (np.floating, np.integer, np.bool_)):
            return value.item()
        if isinstance(value, os.PathLike):
            return os.fspath(value)
        raise TypeError(type(value).__name__)

    def finite(value):
        if isinstance(value, float):
            return value if math.isfinite(value) else None
        if isinstance(value, dict):
            return {k: finite(v) for k, v in value.items()}
        if isinstance(value, list):
            return [finite(v) for v in value]
        return value

    return json.dumps(finite(json.loads(json.dumps(obj, default=default))), indent=2, allow_nan=False) + "\n"


CASES = [
    {"a": np.float32(1.5), "b": np.arange(3), "c": [float("nan"), float("inf"), -float("inf"), 1e-300, -0.0]},
    {"nested": {"e": np.bool_(True), "f": np.int64(7), "g": (1, 2.5, None), "p": Path("/x/y")}, "h": "ü ∑ \"q\""},
    {"i": np.array([[1.0, np.nan], [2, 3]], np.float32), "j": 0.1 + 0.2, "k": True, "l": None, "m": np.float64("nan")},
    {7: "int key", 2.5: "float key", False: "bool key", None: "none key", "s": np.float64(2.0) / 3},
    [1, 2, {"x": float("nan")}, (np.uint8(255), np.int32(-3))],
    3.0,
    "text",
    np.float64(7.25),
]


@pytest.mark.parametrize("obj", CASES, ids=range(len(CASES)))
def test_write_json_bytes_are_those_of_the_old_converter(tmp_path, obj):
    write_json(tmp_path / "x.json", obj)
    assert (tmp_path / "x.json").read_text() == _old_write_json_text(obj)


def test_jsonable_plain_values():
    @dataclasses.dataclass
    class Config:
        a: float = float("inf")
        b: tuple = (1, np.float64(2.0))

    out = jsonable({"c": Config(), "f": np.float64(1.5), "n": np.float64("nan"), "obj": object})
    assert out == {"c": {"a": None, "b": [1, 2.0]}, "f": 1.5, "n": None, "obj": str(object)}
    assert type(out["f"]) is float and type(out["c"]["b"][1]) is float
    assert jsonable({np.int64(3): 1, np.float64(0.5): 2}) == {"3": 1, "0.5": 2}


def test_sha256_helpers_match_the_digests_written_before(tmp_path):
    f = tmp_path / "poses.txt"
    f.write_bytes(os.urandom(3 << 20) + b"tail")  # more than one 1 MiB block
    assert sha256_file(f) == hashlib.sha256(f.read_bytes()).hexdigest()
    payload = {"sampling": {"name": "8k4k", "crop": 50.0, "split": True, "ground_params": {"max_range": 80.0}},
               "seed": 0, "storage": {"compression": None, "level": None}, "frames": [[94, 1234, 10**18]],
               "z": "ü"}
    assert sha256_json(payload) == hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def test_command_line_and_current_command(monkeypatch):
    assert command_line(None) == "—"
    assert command_line(["/usr/bin/kittiodom", "report", "--out", "a b"]) == "kittiodom report --out 'a b'"
    assert command_line(["/x/kittiodom/__main__.py", "prepare"]) == "kittiodom prepare"
    assert command_line(["prepare", "--dry-run"]) == "kittiodom prepare --dry-run"
    monkeypatch.setattr(sys, "argv", ["/venv/bin/kittiodom", "prepare", "--out", "x"])
    assert current_command() == ["kittiodom", "prepare", "--out", "x"] and invoked_as_kittiodom()
    monkeypatch.setattr(sys, "argv", ["/venv/bin/pytest", "-q"])
    assert not invoked_as_kittiodom()
    versions = package_versions()
    assert {"python", "kittiodom", "numpy"} <= set(versions)


def test_claim_output_dir(tmp_path):
    fresh = tmp_path / "fresh"
    assert claim_output_dir(fresh, "report") is False
    fresh.mkdir()
    assert claim_output_dir(fresh, "report") is False
    mark_output_dir(fresh, "report")
    assert output_kind(fresh) == "report" and (fresh / OUTPUT_MARKER).is_file()
    assert claim_output_dir(fresh, "report") is True
    with pytest.raises(InputError, match="output of 'kittiodom report'"):
        claim_output_dir(fresh, "prepare")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    with pytest.raises(InputError, match=r"not a kittiodom report output \(the folder holds thesis.tex\)"):
        claim_output_dir(foreign, "report")
    (foreign / "report.md").write_text("# my notes")  # an output's file name proves nothing: only the marker does
    with pytest.raises(InputError, match="not a kittiodom report output"):
        claim_output_dir(foreign, "report")
    with pytest.raises(InputError, match="not a folder"):
        claim_output_dir(foreign / "thesis.tex", "report")
    assert (foreign / "thesis.tex").read_text() == "keep me"
