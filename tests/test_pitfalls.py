"""The pitfall checks on real trajectories: the official ground truth of 00–10, its conversion to
LiDAR poses, the real ORB-SLAM2 estimate of 00 and its rounded copies."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom import kitti
from kittiodom.app.cli import main
from kittiodom.eval import pitfalls
from kittiodom.trajectory import Trajectory

SEQUENCES = [f"{i:02d}" for i in range(11)]


def _gt(seq: str) -> Trajectory:
    return kitti.read_poses(KITTI / "poses" / f"{seq}.txt")


def _lidar(seq: str) -> Trajectory:
    """The ground truth as a LiDAR tool writes it: ``Q = Tr⁻¹ P Tr``."""
    Tr = kitti.read_tr(KITTI / "sequences" / seq / "calib.txt")
    return Trajectory.dense(np.linalg.inv(Tr) @ _gt(seq).poses @ Tr)


@pytest.mark.parametrize("seq", SEQUENCES)
def test_lidar_frame_poses_are_told_from_camera_poses(seq):
    gt = _gt(seq)
    assert pitfalls.forward_axis(gt.poses) == 2  # camera-0: forward along z
    assert pitfalls.frame_pitfalls(gt, gt) == []
    (found,) = pitfalls.frame_pitfalls(_lidar(seq), gt)
    assert found.code == "lidar-frame" and "frame=velodyne" in found.fix
    (reverse,) = pitfalls.frame_pitfalls(gt, _lidar(seq))
    assert reverse.code == "camera-frame"


def test_a_real_estimate_in_the_right_frame_raises_nothing():
    est = kitti.read_poses(TRAJECTORIES / "kitti00_orb_slam2.txt")
    assert pitfalls.frame_pitfalls(est, _gt("00")) == []
    assert pitfalls.rotation_pitfalls(est) == []


def test_rounded_rotation_blocks_are_reported():
    est = kitti.read_poses(TRAJECTORIES / "kitti00_orb_slam2.txt")
    rounded = Trajectory.dense(np.round(est.poses, 4))
    (found,) = pitfalls.rotation_pitfalls(rounded)
    assert found.code == "not-orthonormal" and "nearest rotations" in found.fix
    assert pitfalls.rotation_pitfalls(_gt("00")) == []  # the official poses' own rounding is below it


def test_a_drive_shorter_than_the_shortest_segment():
    gt = _gt("00")
    short = Trajectory.dense(gt.poses[:60])
    assert short.path_length() < 100
    (found,) = pitfalls.short_drive_pitfalls(short.path_length())
    assert found.code == "short-drive" and "100 m" in found.message
    assert pitfalls.short_drive_pitfalls(gt.path_length()) == []


def test_a_public_sequence_without_ground_truth(tmp_path):
    (found,) = pitfalls.missing_ground_truth_pitfalls("00", tmp_path / "poses" / "00.txt")
    assert found.code == "no-ground-truth" and str(tmp_path / "poses" / "00.txt") in found.message
    assert pitfalls.missing_ground_truth_pitfalls("11", tmp_path / "poses" / "11.txt") == []
    assert found.line("ROOT").startswith("warning: ROOT: KITTI sequence 00")


# --- through evaluate: a warning on stderr naming the file, and in metrics.json ------------------


def _evaluate_file(results: Path, root: Path, out: Path, *extra: str) -> int:
    return main(["evaluate", "--estimator", f"file:{results}", "--dataset", str(root), "--sequences", "00",
                 "--out", str(out), "--no-plots", "--quiet", *extra])


def _warnings(out: Path) -> list[str]:
    doc = json.loads((out / "metrics.json").read_text())["sequences"]["00"]
    return [w["code"] for w in doc.get("warnings", [])]


def _write(folder: Path, poses: np.ndarray, fmt: str = "%.12e") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    np.savetxt(folder / "00.txt", poses[:, :3, :].reshape(len(poses), 12), fmt=fmt)
    return folder


def test_evaluate_warns_of_lidar_frame_poses_and_the_fix_silences_it(tmp_path, capsys):
    results = _write(tmp_path / "lidar", _lidar("00").poses)
    assert _evaluate_file(results, KITTI, tmp_path / "as-given") == 0
    err = capsys.readouterr().err
    assert f"warning: {results / '00.txt'}: " in err and "frame=velodyne" in err
    assert _warnings(tmp_path / "as-given") == ["lidar-frame"]
    assert _evaluate_file(results, KITTI, tmp_path / "fixed", "--param", "frame=velodyne") == 0
    assert "warning" not in capsys.readouterr().err and _warnings(tmp_path / "fixed") == []


def test_evaluate_warns_of_rounded_rotations(tmp_path, capsys):
    est = kitti.read_poses(TRAJECTORIES / "kitti00_orb_slam2.txt").poses
    assert _evaluate_file(_write(tmp_path / "r4", est, "%.4f"), KITTI, tmp_path / "out") == 0
    assert "from orthonormal" in capsys.readouterr().err
    assert _warnings(tmp_path / "out") == ["not-orthonormal"]


def test_evaluate_warns_of_a_public_sequence_without_ground_truth(tmp_path, tiny_kitti_root, capsys):
    root = tiny_kitti_root({"00": None})
    (root / "poses" / "00.txt").unlink()
    results = tmp_path / "orb"
    results.mkdir()
    (results / "00.txt").write_bytes((TRAJECTORIES / "kitti00_orb_slam2.txt").read_bytes())
    assert _evaluate_file(results, root, tmp_path / "out") == 0
    err = capsys.readouterr().err
    assert "KITTI sequence 00 has public ground truth" in err and str(root / "poses" / "00.txt") in err
    assert _warnings(tmp_path / "out") == ["no-ground-truth"]


def test_evaluate_explains_an_undefined_drift_on_a_short_drive(tmp_path, tiny_kitti_root, capsys):
    root = tiny_kitti_root({"00": 60})
    results = _write(tmp_path / "short", _gt("00").poses[:60])
    assert _evaluate_file(results, root, tmp_path / "out") == 0
    assert "shorter than the devkit's shortest segment" in capsys.readouterr().err
    doc = json.loads((tmp_path / "out" / "metrics.json").read_text())["sequences"]["00"]
    assert doc["t_rel_pct"] is None and _warnings(tmp_path / "out") == ["short-drive"]


def test_the_summary_table_explains_an_undefined_drift_and_stars_only_a_real_minimum(tmp_path, tiny_kitti_root,
                                                                                    capsys):
    root = tiny_kitti_root({"00": 60})
    results = _write(tmp_path / "short", _gt("00").poses[:60])
    shifted = _gt("00").poses[:60].copy()
    shifted[1:, 0, 3] += 0.1
    other = _write(tmp_path / "other", shifted)
    assert main(["evaluate", "--estimator", f"file:{results}", "--estimator", f"file:{other}", "--dataset", str(root),
                 "--sequences", "00", "--out", str(tmp_path / "out"), "--no-plots"]) == 0
    out = capsys.readouterr().out
    assert "t_rel —: the drive is shorter than the shortest devkit segment (100 m)" in out
    assert "lowest t_rel" not in out  # no t_rel at all: nothing is starred, no footnote for a star


@pytest.mark.parametrize("seq", SEQUENCES)
def test_a_duplicated_ground_truth_line_is_reported_and_the_real_ones_pass(seq):
    gt = _gt(seq)
    assert pitfalls.ground_truth_pitfalls(gt, len(gt)) == []
    doubled = Trajectory.dense(np.insert(gt.poses, 50, gt.poses[50], axis=0))
    found = pitfalls.ground_truth_pitfalls(doubled, len(gt))
    assert [p.code for p in found] == ["repeated-pose", "pose-count"]
    assert "line 52 repeats line 51" in found[0].message
    assert f"{len(gt) + 1} poses, times.txt {len(gt)} times" in found[1].message


def test_evaluate_warns_of_a_duplicated_ground_truth_line(tmp_path, capsys):
    root = tmp_path / "kitti"
    (root / "poses").mkdir(parents=True)
    (root / "sequences" / "00").mkdir(parents=True)
    lines = (KITTI / "poses" / "00.txt").read_text().splitlines()
    (root / "poses" / "00.txt").write_text("\n".join([*lines[:51], lines[50], *lines[51:]]) + "\n")
    (root / "sequences" / "00" / "calib.txt").write_text((KITTI / "sequences" / "00" / "calib.txt").read_text())
    est = tmp_path / "est"
    est.mkdir()
    (est / "00.txt").write_text((root / "poses" / "00.txt").read_text())
    assert main(["evaluate", "--estimator", f"file:{est}", "--dataset", str(root), "--sequences", "00", "--out",
                 str(tmp_path / "out"), "--quiet", "--no-plots"]) == 0
    assert "ground-truth line 52 repeats line 51 exactly" in capsys.readouterr().err
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())["sequences"]["00"]
    assert [w["code"] for w in m["warnings"]] == ["repeated-pose"]
