"""Trajectory alignment before scoring: ``none``, ``se3``, ``sim3``, ``scale``.

Both trajectories are first re-anchored at their first common frame (``P_0⁻¹ · P_i``), as the
KITTI evaluation tools do; ``none`` stops there. The others fit the estimated positions to the
ground-truth positions: ``se3`` rotation + translation (Umeyama, no scale), ``sim3`` with
scale, ``scale`` a scale factor only (least squares ``s = Σ gᵢ·eᵢ / Σ eᵢ·eᵢ``).
"""

from __future__ import annotations

import typing

import numpy as np

Alignment = typing.Literal["none", "se3", "sim3", "scale"]
ALIGNMENTS: tuple[str, ...] = typing.get_args(Alignment)


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``R, t, s`` with ``target ≈ s · R · source + t`` for (N, 3) point sets."""
    mu_s = source.mean(axis=0)
    mu_t = target.mean(axis=0)
    xs = source - mu_s
    xt = target - mu_t
    cov = xt.T @ xs / len(source)
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / (xs**2).sum(axis=1).mean()) if with_scale else 1.0
    t = mu_t - s * R @ mu_s
    return R, t, s


def align(gt_poses: np.ndarray, est_poses: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray, dict]:
    """Align estimated poses to ground truth of the same frames; returns (gt, est, info).

    ``info`` holds the applied ``scale`` and the 4x4 ``transform`` (identity for ``none``).
    """
    if method not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {method!r}; choose one of {', '.join(ALIGNMENTS)}")
    gt = np.linalg.inv(gt_poses[0]) @ gt_poses
    est = np.linalg.inv(est_poses[0]) @ est_poses
    scale, M = 1.0, np.eye(4)
    if method == "scale":
        e, g = est[:, :3, 3], gt[:, :3, 3]
        denom = float((e * e).sum())
        scale = float((g * e).sum()) / denom if denom > 0 else 1.0
    elif method in ("se3", "sim3") and len(est) >= 3:
        R, t, scale = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=method == "sim3")
        M[:3, :3], M[:3, 3] = R, t
    if method != "none":
        est = est.copy()
        est[:, :3, 3] *= scale
        est = M @ est
    return gt, est, {"scale": scale, "transform": M}
