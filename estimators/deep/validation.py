"""What a training epoch's validation reports besides RTE / RRE: the yaw error.

Labels and estimates are velodyne-frame transforms ``T_{i,i+1}`` (B, 4, 4).
"""

from __future__ import annotations

import numpy as np

from kittiodom.transforms import to_vector


def yaw_errors(T_gt: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """Absolute yaw errors (°): the difference of the rotations about the velodyne z axis (up;
    ``gamma`` of :func:`~kittiodom.transforms.to_vector`), wrapped to ±180°."""
    d = to_vector(T_est)[:, 2] - to_vector(T_gt)[:, 2]
    return np.abs(np.degrees(np.angle(np.exp(1j * d))))
