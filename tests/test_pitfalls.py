"""The pitfall checks on real trajectories: the official ground truth of 00–10, its conversion to
LiDAR poses, the real ORB-SLAM2 estimate of 00 and its rounded copies."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import KITTI, TRAJECTORIES

from kittiodom import kitti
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
