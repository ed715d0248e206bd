"""A scan with non-finite coordinates, or an empty one, is a bad frame for every command alike:
refused naming the file (exit 2), or skipped / counted with --skip-bad / --keep-going; never
passed on into shards or trajectories."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kittiodom import kitti
from kittiodom.app.cli import main


@pytest.fixture
def root(tiny_kitti_root):
    root = tiny_kitti_root({"00": None}, scans=True)
    velo = root / "sequences" / "00" / "velodyne"
    points = kitti.read_scan(velo / "000095.bin").copy()
    points[:7999, 0] = np.nan
    points[-1, 2] = np.inf
    kitti.write_scan(velo / "000095.bin", points)
    return root


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_prepare_refuses_or_skips_a_scan_with_nan(root, tmp_path, capsys):
    (root / "poses" / "00.txt").unlink()  # the four scans as frames of a sequence without ground truth
    out = tmp_path / "shards"
    args = ["prepare", "--dataset", str(root), "--sequences", "00", "--sampling", "256+128", "--out", str(out)]
    assert main(args) == 2
    err = _err(capsys)
    assert "000095.bin" in err and "8000 of" in err and "non-finite" in err
    assert main([*args, "--skip-bad"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    skipped = [s["frame"] for s in manifest["skipped"]]
    assert skipped == [95]


@pytest.mark.parametrize("estimator", ["icp", "kiss-icp"])
def test_evaluate_refuses_or_counts_a_bad_scan(root, tmp_path, capsys, estimator):
    args = ["evaluate", "--estimator", estimator, "--dataset", str(root), "--sequences", "00", "--no-plots", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 2
    assert "000095.bin" in _err(capsys)
    assert not (tmp_path / "a").exists()
    assert main([*args, "--out", str(tmp_path / "b"), "--keep-going"]) == 0
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert metrics["sequences"]["00"]["failed_frames"] >= 1
    failures = json.loads((tmp_path / "b" / "failures.json").read_text())
    assert failures[0]["frame"] == 95 and failures[0]["stage"] == "load"


def test_an_empty_scan_is_a_bad_frame(root, tmp_path, capsys):
    (root / "sequences" / "00" / "velodyne" / "000198.bin").write_bytes(b"")
    args = ["evaluate", "--estimator", "kiss-icp", "--dataset", str(root), "--sequences", "00", "--no-plots",
            "--quiet", "--frames", "190:200"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 2
    err = _err(capsys)
    assert "000198.bin" in err and "empty scan" in err
    assert main([*args, "--out", str(tmp_path / "b"), "--keep-going"]) == 0
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert metrics["sequences"]["00"]["failed_frames"] >= 1


def test_register_refuses_a_scan_with_nan(root, capsys):
    velo = root / "sequences" / "00" / "velodyne"
    assert main(["register", "--estimator", "icp", str(velo / "000094.bin"), str(velo / "000095.bin")]) == 2
    assert "non-finite" in _err(capsys)
