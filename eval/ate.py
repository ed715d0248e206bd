"""Absolute trajectory error: RMSE of position differences after alignment (metres)."""

from __future__ import annotations

import numpy as np


def ate_rmse(gt: np.ndarray, est: np.ndarray) -> float:
    """RMSE in metres of the translation differences of aligned (N, 4, 4) poses."""
    diff = gt[:, :3, 3] - est[:, :3, 3]
    return float(np.sqrt((diff**2).sum(axis=1).mean()))
