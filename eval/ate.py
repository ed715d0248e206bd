"""Absolute trajectory error: RMSE of position differences after alignment (metres), and the per-frame
position and rotation errors it is made of."""

from __future__ import annotations

import numpy as np


def ate_rmse(gt: np.ndarray, est: np.ndarray) -> float:
    """RMSE in metres of the translation differences of aligned (N, 4, 4) poses."""
    diff = gt[:, :3, 3] - est[:, :3, 3]
    return float(np.sqrt((diff**2).sum(axis=1).mean()))


def frame_pose_errors(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame of aligned (N, 4, 4) poses with true rotations: the position distance (m) and the
    rotation angle of ``G_i⁻¹ Ĝ_i`` (deg, from the trace, clipped to [-1, 1])."""
    dist = np.linalg.norm(gt[:, :3, 3] - est[:, :3, 3], axis=1)
    trace = np.einsum("nji,nji->n", gt[:, :3, :3], est[:, :3, :3])  # trace(R_gtᵀ R_est)
    angle = np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))
    return dist, angle
