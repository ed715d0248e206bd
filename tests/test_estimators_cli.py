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
    assert "kind: trajectory source; spec: file:DIR" in out
    assert "kind: estimator, pairwise" in out
    assert "shipped models: deep:pretrained" in out  # the shipped model (kittiodom/data/pretrained)
    voxel = next(ln for ln in out.splitlines() if ln.split()[:1] == ["voxel_size"] and "0.3" in ln)
    assert voxel.split()[1:] == ["float", "default", "0.3", ">=", "0.01,", "<=", "10"]  # name, type, default, range
    assert "Voxel edge for ``input=voxel``" in out  # the field's docstring
    assert ">= 0.25, <= 10 or none" in out  # kiss-icp's optional voxel_size


def test_json(capsys):
    assert main(["estimators", "--json"]) == 0
    entries = {e["name"]: e for e in json.loads(capsys.readouterr().out)}
    assert set(BUILTINS) <= set(entries)
    icp = entries["icp"]
    assert icp["origin"] == "built-in" and icp["kind"] == "estimator" and icp["pairwise"] is True
    voxel = icp["parameters"]["voxel_size"]
    assert {k: voxel[k] for k in ("type", "default", "range", "optional")} == {
        "type": "float", "default": 0.3, "range": ">= 0.01, <= 10", "optional": False}
    assert icp["parameters"]["max_iterations"]["range"] == ">= 1, <= 100000"
    assert icp["parameters"]["method"]["type"] == "point-to-plane|point-to-point"
    kiss = entries["kiss-icp"]
    assert kiss["pairwise"] is True  # a fresh pipeline registers two scans; in a sequence it keeps its map
    assert entries["deep"]["pretrained"] == ["deep:pretrained"]
    assert kiss["parameters"]["voxel_size"]["default"] is None and kiss["parameters"]["voxel_size"]["optional"]
    assert entries["file"]["kind"] == "trajectory source" and "pairwise" not in entries["file"]
    assert entries["file"]["spec"] == "file:DIR"
