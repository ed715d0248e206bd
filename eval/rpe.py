"""Frame-to-frame errors (RTE / RRE), the paper's main target.

For each consecutive pair, ``E_i = (P_i⁻¹ P_{i+1})⁻¹ (P̂_i⁻¹ P̂_{i+1})``; RTE = ‖trans(E_i)‖ in
metres, RRE = angle(E_i) in degrees: :func:`kittiodom.labels.relative_errors` of the camera-frame
labels (the one definition, shared with training).
"""

from __future__ import annotations

import numpy as np

from kittiodom.labels import relative_errors


def frame_errors(
    gt: np.ndarray, est: np.ndarray, consecutive: np.ndarray | None = None, inv_gt=None, inv_est=None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair ``(rte_m, rre_deg)`` for poses (N, 4, 4) of the same frames.

    ``consecutive`` (N-1,) marks pairs whose frames are adjacent; others are left out.
    ``inv_gt`` / ``inv_est`` are the poses' inverses where the caller has them already.
    """
    inv_gt = np.linalg.inv(gt) if inv_gt is None else inv_gt
    inv_est = np.linalg.inv(est) if inv_est is None else inv_est
    T_gt = inv_gt[1:] @ gt[:-1]  # true labels P_{i+1}⁻¹ P_i
    M_est = inv_est[:-1] @ est[1:]  # estimated ego-motions P̂_i⁻¹ P̂_{i+1} = T̂⁻¹
    if consecutive is not None:
        T_gt, M_est = T_gt[consecutive], M_est[consecutive]
    return relative_errors(T_gt, M_est=M_est)
