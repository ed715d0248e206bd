"""ATE and RTE/RRE are computed on true rotations, so that how a file rounded its numbers does not
change them; the devkit's drift keeps its own arithmetic on the poses as read."""

from __future__ import annotations

import numpy as np
from conftest import KITTI, TRAJECTORIES
from scipy.spatial.transform import Rotation

from kittiodom import kitti
from kittiodom.eval.metrics import evaluate_sequence
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import from_rt, nearest_rigid, rigidity_error


def _scores(est: np.ndarray, gt: np.ndarray) -> dict:
    return evaluate_sequence(Trajectory.dense(gt), Trajectory.dense(est)).values


def test_nearest_rigid_keeps_rotations_and_projects_the_rest():
    R = Rotation.from_euler("xyz", [0.3, -1.2, 2.0]).as_matrix()
    T = from_rt(R, np.array([1.0, 2.0, 3.0]))
    assert np.abs(nearest_rigid(T) - T).max() < 1e-14
    bent = T.copy()
    bent[:3, :3] += np.array([[1e-3, -2e-3, 0.0], [0.0, 5e-4, 1e-3], [3e-3, 0.0, -1e-3]])
    fixed = nearest_rigid(bent)
    assert rigidity_error(bent) > 1e-3 and rigidity_error(fixed) < 1e-14
    assert np.linalg.det(fixed[:3, :3]) > 0 and np.array_equal(fixed[:3, 3], bent[:3, 3])
    assert np.abs(fixed[:3, :3] - R).max() < 5e-3  # the nearest rotation is the one it was bent from
    flipped = np.diag([1.0, 1.0, -1.0, 1.0])  # a reflection becomes a rotation, not a reflection
    assert np.linalg.det(nearest_rigid(flipped)[:3, :3]) > 0


def test_a_real_estimate_rounded_to_four_decimals_scores_as_the_original():
    """ORB-SLAM2 on KITTI 00 written with %.4f: RRE within 2 % of the unrounded figure (it was 3.6×
    with the angle formula fed the rounded blocks); the drift of the rounded file is the devkit's."""
    gt = kitti.read_poses(KITTI / "poses" / "00.txt").poses
    est = kitti.read_poses(TRAJECTORIES / "kitti00_orb_slam2.txt").poses
    rounded = np.round(est, 4)
    assert rigidity_error(rounded).max() > 1e-5  # far enough from orthonormal to matter
    raw, four = _scores(est, gt), _scores(rounded, gt)
    assert abs(four["rre_deg"] - raw["rre_deg"]) < 0.02 * raw["rre_deg"]
    assert abs(four["rte_m"] - raw["rte_m"]) < 0.02 * raw["rte_m"]
    assert abs(four["ate_m"] - raw["ate_m"]) < 1e-3 * raw["ate_m"]
    assert 0.05 < raw["rre_deg"] < 0.07  # ORB-SLAM2's frame-to-frame error on 00, in degrees
    assert abs(four["t_rel_pct"] - raw["t_rel_pct"]) < 1e-3  # the devkit's own arithmetic, on the rounded poses


def test_the_drift_is_computed_on_the_poses_as_read():
    """Projecting the rotations would change the devkit's r_rel; it is computed from the file's blocks."""
    gt = kitti.read_poses(KITTI / "poses" / "00.txt").poses[:600]
    est = np.round(kitti.read_poses(TRAJECTORIES / "kitti00_orb_slam2.txt").poses[:600], 3)
    as_read = evaluate_sequence(Trajectory.dense(gt), Trajectory.dense(est)).values
    projected = evaluate_sequence(Trajectory.dense(gt), Trajectory.dense(nearest_rigid(est))).values
    assert as_read["r_rel_deg_per_100m"] != projected["r_rel_deg_per_100m"]
    assert abs(as_read["rre_deg"] - projected["rre_deg"]) < 1e-9 * as_read["rre_deg"]
