"""Frame-to-frame errors (RTE / RRE), the paper's main target.

For each consecutive pair, ``E_i = (P_i⁻¹ P_{i+1})⁻¹ (P̂_i⁻¹ P̂_{i+1})``; RTE = ‖trans(E_i)‖ in
metres, RRE = angle(E_i) in degrees.
"""

from __future__ import annotations

import numpy as np

from kittiodom.transforms import rotation_angle


def frame_errors(
    gt: np.ndarray, est: np.ndarray, consecutive: np.ndarray | None = None, inv_gt=None, inv_est=None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair ``(rte_m, rre_deg)`` for poses (N, 4, 4) of the same frames.

    ``consecutive`` (N-1,) marks pairs whose frames are adjacent; others are left out.
    """
    inv_gt = np.linalg.inv(gt) if inv_gt is None else inv_gt
    inv_est = np.linalg.inv(est) if inv_est is None else inv_est
    d_gt_inv = inv_gt[1:] @ gt[:-1]
    d_est = inv_est[:-1] @ est[1:]
    if consecutive is not None:
        d_gt_inv, d_est = d_gt_inv[consecutive], d_est[consecutive]
    E = d_gt_inv @ d_est
    return np.sqrt((E[:, :3, 3] ** 2).sum(axis=1)), np.degrees(rotation_angle(E))
