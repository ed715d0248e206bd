"""Hostile values that used to write outside --out or crash: labels and ids that are path steps, and
thread counts out of range (a segfault in torch for 100000)."""

from __future__ import annotations

import json
import shutil

import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom.app.cli import main

SCANS = KITTI / "sequences" / "00" / "velodyne"


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("label", [".", ".."])
def test_a_label_that_is_a_path_step_is_refused(tmp_path, capsys, label):
    results = tmp_path / "orb"
    results.mkdir()
    shutil.copy(TRAJECTORIES / "kitti00_orb_slam2.txt", results / "00.txt")
    mine = tmp_path / "00.txt"
    mine.write_text("the user's own file\n")
    out = tmp_path / "ev"
    assert main(["evaluate", "--estimator", f"file:{results}", "--label", label, "--estimator", f"file:{results}",
                 "--dataset", str(KITTI), "--sequences", "00", "--out", str(out), "--no-plots", "--quiet"]) == 2
    assert "--label" in _one_error_line(capsys)
    assert mine.read_text() == "the user's own file\n" and not out.exists()


def test_a_folder_id_that_is_a_path_step_is_refused(tmp_path, capsys):
    folder = tmp_path / "scans"
    folder.mkdir()
    shutil.copy(SCANS / "000094.bin", folder)
    shutil.copy(SCANS / "000095.bin", folder)
    (folder / "dataset.json").write_text(json.dumps({"id": ".."}))
    assert main(["evaluate", "--estimator", "identity", "--dataset", f"folder:{folder}", "--out",
                 str(tmp_path / "ev"), "--no-plots", "--quiet"]) == 2
    assert "'id'" in _one_error_line(capsys)


def test_thread_counts_are_bounded(tmp_path, capsys):
    pytest.importorskip("torch")
    pair = [str(SCANS / "000094.bin"), str(SCANS / "000095.bin")]
    assert main(["register", "--estimator", "deep:pretrained", "--param", "threads=100000", *pair]) == 2
    assert "threads" in _one_error_line(capsys)
    assert main(["train-temporal", "--from", "pretrained", "--features", "fclf", "--shards", str(tmp_path),
                 "--out", str(tmp_path / "t"), "--threads", "-1"]) == 2
    assert "--threads" in _one_error_line(capsys)


@pytest.mark.parametrize("a", ["1e-300", "0.05"])
def test_a_rebalancing_that_would_explode_is_refused(tmp_path, capsys, a):
    """On the real ground truth of 00–08: --a 1e-300 gave 5.8e17 repeats of a pair, --a 0.05 1e9 pairs an epoch."""
    argv = ["prepare", "--dataset", str(KITTI), "--sequences", "00-08", "--out", str(tmp_path / "p"), "--dry-run",
            "--augment"]
    assert main([*argv, "--a", a]) == 2
    err = _one_error_line(capsys)
    assert "at most 100" in err and "raise --a or --D" in err
    assert main([*argv, "--a", "0.3"]) == 0  # 96 uses a pair: heavy, but allowed
