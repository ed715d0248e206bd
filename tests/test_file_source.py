"""``file:PATH`` takes trajectories as other tools write them: a folder or one file, KISS-ICP's
names, TUM told from the content, ``~``, and poses in the LiDAR frame (``frame=velodyne``).
All on the real ORB-SLAM2 estimate and the official ground truth of KITTI 00."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom import kitti, tum
from kittiodom.app.cli import main
from kittiodom.trajectory import Trajectory

ORB = TRAJECTORIES / "kitti00_orb_slam2.txt"
ORB_T_REL = 0.69973  # the devkit's t_rel of ORB-SLAM2 on 00, float64 (test_metrics_devkit)


def _evaluate(spec: str, out: Path, root: Path = KITTI, sequences: str = "00", *extra: str) -> int:
    return main(["evaluate", "--estimator", spec, "--dataset", str(root), "--sequences", sequences,
                 "--out", str(out), "--no-plots", "--quiet", *extra])


def _t_rel(out: Path, seq: str = "00") -> float:
    return json.loads((out / "metrics.json").read_text())["sequences"][seq]["t_rel_pct"]


@pytest.fixture
def root_00(tmp_path, tiny_kitti_root):
    root = tiny_kitti_root({"00": None})
    i = np.arange(4541)
    kitti.write_times(root / "sequences" / "00" / "times.txt", 0.1036 * i + 0.0004 * np.sin(i))
    return root


def test_a_single_file_and_a_home_path(tmp_path, monkeypatch):
    (tmp_path / "orb").mkdir()
    (tmp_path / "orb" / "00.txt").write_bytes(ORB.read_bytes())
    assert _evaluate(f"file:{tmp_path / 'orb' / '00.txt'}", tmp_path / "one") == 0
    assert abs(_t_rel(tmp_path / "one") - ORB_T_REL) < 1e-4
    monkeypatch.setenv("HOME", str(tmp_path))
    assert _evaluate("file:~/orb", tmp_path / "home") == 0
    assert _t_rel(tmp_path / "home") == _t_rel(tmp_path / "one")


def test_a_file_without_an_id_serves_the_one_sequence_evaluated(tmp_path, capsys):
    path = tmp_path / "orb_estimate.txt"
    path.write_bytes(ORB.read_bytes())
    assert _evaluate(f"file:{path}", tmp_path / "one") == 0
    assert abs(_t_rel(tmp_path / "one") - ORB_T_REL) < 1e-4
    capsys.readouterr()
    assert _evaluate(f"file:{path}", tmp_path / "two", KITTI, "00,01") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and "one file serves one sequence" in err


def test_a_file_named_for_another_sequence_is_refused(tmp_path, capsys):
    path = tmp_path / "05.txt"
    path.write_bytes(ORB.read_bytes())
    assert _evaluate(f"file:{path}", tmp_path / "out") == 2
    assert "holds sequence 05, not 00" in capsys.readouterr().err


def test_kiss_icp_names_in_a_folder(tmp_path, root_00):
    kiss = tmp_path / "kiss"
    kiss.mkdir()
    (kiss / "00_poses_kitti.txt").write_bytes(ORB.read_bytes())
    assert _evaluate(f"file:{kiss}", tmp_path / "ev-kitti", root_00) == 0
    assert abs(_t_rel(tmp_path / "ev-kitti") - ORB_T_REL) < 1e-4
    (kiss / "00_poses_kitti.txt").unlink()
    times = kitti.read_times(root_00 / "sequences" / "00" / "times.txt")
    tum.write_tum(kiss / "00_poses_tum.txt", times, kitti.read_poses(ORB).poses)
    assert _evaluate(f"file:{kiss}", tmp_path / "tum", root_00) == 0  # TUM told from the content
    assert abs(_t_rel(tmp_path / "tum") - ORB_T_REL) < 1e-3


def test_tum_content_in_a_txt_file_with_a_header(tmp_path, root_00):
    results = tmp_path / "results"
    times = kitti.read_times(root_00 / "sequences" / "00" / "times.txt")
    text = tum.format_tum(times, kitti.read_poses(ORB).poses)
    results.mkdir()
    (results / "00.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + text)
    assert _evaluate(f"file:{results}", tmp_path / "out", root_00) == 0
    assert abs(_t_rel(tmp_path / "out") - ORB_T_REL) < 1e-3


def test_a_line_of_neither_format_names_the_file_and_both_formats(tmp_path, capsys):
    results = tmp_path / "results"
    results.mkdir()
    (results / "00.txt").write_text("1 2 3 4 5 6 7 8 9\n")
    assert _evaluate(f"file:{results}", tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert f"{results / '00.txt'}:1" in err and "KITTI" in err and "TUM" in err


def test_velodyne_frame_ground_truth_scores_zero_with_the_frame_parameter(tmp_path):
    """The official poses of 00 converted to LiDAR poses Q = Tr⁻¹ P Tr: scored as they are they
    look like a bad estimate; with frame=velodyne they are the ground truth again (t_rel 0)."""
    Tr = kitti.read_tr(KITTI / "sequences" / "00" / "calib.txt")
    P = kitti.read_poses(KITTI / "poses" / "00.txt").poses
    results = tmp_path / "lidar"
    results.mkdir()
    kitti.write_poses(results / "00.txt", np.linalg.inv(Tr) @ P @ Tr)
    assert _evaluate(f"file:{results}", tmp_path / "as-camera") == 0
    assert _t_rel(tmp_path / "as-camera") > 50
    assert _evaluate(f"file:{results}", tmp_path / "velodyne", KITTI, "00", "--param", "frame=velodyne") == 0
    assert _t_rel(tmp_path / "velodyne") < 1e-3


def test_frames_select_a_files_poses_and_the_written_pair_matches(tmp_path):
    """--frames applies to file: estimates; the estimate and gt/NN.txt written cover the same frames, so
    the pair re-scores to the same figures (the devkit port reads it as the official binary would)."""
    import devkit_port

    results = tmp_path / "orb"
    results.mkdir()
    (results / "00.txt").write_bytes(ORB.read_bytes())
    out = tmp_path / "part"
    assert _evaluate(f"file:{results}", out, KITTI, "00", "--frames", "10:30") == 0
    doc = json.loads((out / "metrics.json").read_text())["sequences"]["00"]
    written, gt = kitti.read_poses(out / "00.txt"), kitti.read_poses(out / "gt" / "00.txt")
    assert doc["frames"] == 20 and list(written.frames) == list(gt.frames) == list(range(10, 30))
    full = kitti.read_poses(KITTI / "poses" / "00.txt")
    assert doc["path_length_m"] == pytest.approx(Trajectory.dense(full.poses[10:30]).path_length())
    out = tmp_path / "head"
    assert _evaluate(f"file:{results}", out, KITTI, "00", "--frames", "0:2000") == 0
    doc = json.loads((out / "metrics.json").read_text())["sequences"]["00"]
    port = devkit_port.evaluate(devkit_port.load_poses(out / "gt" / "00.txt"), devkit_port.load_poses(out / "00.txt"))
    assert doc["frames"] == 2000 and doc["t_rel_pct"] == pytest.approx(port["t_rel_pct"], rel=1e-9)


def test_tum_content_forced_as_kitti_suggests_the_tum_format(tmp_path, root_00, capsys):
    results = tmp_path / "results"
    results.mkdir()
    times = kitti.read_times(root_00 / "sequences" / "00" / "times.txt")
    (results / "00.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + tum.format_tum(times, kitti.read_poses(ORB).poses))
    assert _evaluate(f"file:{results}", tmp_path / "out", root_00, "00", "--format", "kitti") == 2
    err = capsys.readouterr().err.strip()
    assert f"{results / '00.txt'}:1" in err and "--format tum" in err
