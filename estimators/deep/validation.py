"""What a training epoch's validation reports besides RTE / RRE: the yaw and displacement errors.

Labels and estimates are velodyne-frame transforms ``T_{i,i+1}`` (B, 4, 4).
"""

from __future__ import annotations

import numpy as np

from kittiodom.transforms import to_vector

LEVER_ARM = 25.0
"""Metres: the range at which a rotation error is turned into a displacement (:func:`displacement_errors`);
the median range of the embedding level's centres on KITTI, where a 0.3° yaw moves a point by 13 cm."""


def yaw_errors(T_gt: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """Absolute yaw errors (°): the difference of the rotations about the velodyne z axis (up;
    ``gamma`` of :func:`~kittiodom.transforms.to_vector`), wrapped to ±180°."""
    d = to_vector(T_est)[:, 2] - to_vector(T_gt)[:, 2]
    return np.abs(np.degrees(np.angle(np.exp(1j * d))))


def displacement_errors(rte_m: np.ndarray, rre_deg: np.ndarray) -> np.ndarray:
    """The error in metres of a point :data:`LEVER_ARM` away: ``RTE + LEVER_ARM · RRE`` (RRE in radians)."""
    return rte_m + LEVER_ARM * np.radians(rre_deg)
