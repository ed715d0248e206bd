"""``kittiodom estimators``: every built-in with a one-line description; parameters with --verbose."""

from __future__ import annotations

import json

from kittiodom.app.cli import main

BUILTINS = ("identity", "constant-velocity", "icp", "kiss-icp", "file")


def test_lists_builtins_one_line_each(capsys):
    assert main(["estimators"]) == 0
    lines = capsys.readouterr().out.splitlines()
    for name in BUILTINS:
        matching = [ln for ln in lines if ln.split()[0] == name]
        assert len(matching) == 1, name
        assert len(matching[0].split()) > 3  # a description follows the name
    assert not any(ln.startswith(" ") for ln in lines)  # no parameter lines without --verbose


def test_verbose_lists_parameters_with_defaults(capsys):
    assert main(["estimators", "--verbose"]) == 0
    out = capsys.readouterr().out
    assert "max_correspondence_distance" in out and "point-to-plane|point-to-point" in out
    assert "correct_scan" in out and "speed" in out and "0.958" in out
    assert "spec: file:DIR" in out


def test_json(capsys):
    assert main(["estimators", "--json"]) == 0
    entries = {e["name"]: e for e in json.loads(capsys.readouterr().out)}
    assert set(BUILTINS) <= set(entries)
    icp = entries["icp"]
    assert icp["origin"] == "built-in" and icp["input"] == "raw"
    assert icp["parameters"]["voxel_size"] == {"type": "float", "default": 0.3}
    assert entries["kiss-icp"]["parameters"]["voxel_size"]["default"] is None
