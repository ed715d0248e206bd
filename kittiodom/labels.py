"""Frame-to-frame labels and trajectory integration (``docs/conventions.md``).

- camera pose ``P_i``: camera-i → camera-0 of frame 0 (the KITTI pose files);
- LiDAR pose ``Q_i = Tr⁻¹ · P_i · Tr``: velodyne-i → velodyne-0;
- label ``T_{i,i+1} = Q_{i+1}⁻¹ · Q_i``: maps a point in frame i into frame i+1 (the paper's
  Eq. 1); it is the inverse of the ego-motion ``Q_i⁻¹ · Q_{i+1}``;
- integration ``Q_{i+1} = Q_i · T_{i,i+1}⁻¹`` from ``Q_0 = I``;
- frame-to-frame errors (RTE / RRE) of an estimate ``T̂``: :func:`relative_errors` of
  ``E = T · T̂⁻¹``.

Inverses are general matrix inverses: KITTI's rotations are orthonormal only to ~1e-7, and Rᵀ
would make ``integrate(frame_to_frame(Q))`` drift by centimetres over a long sequence.
"""

from __future__ import annotations

import numpy as np

from kittiodom.transforms import inverse, rotation_angle, translation_norm


def camera_to_lidar(P: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Camera-frame poses or transforms (..., 4, 4) → velodyne frame: ``Tr⁻¹ · P · Tr``."""
    return np.linalg.inv(Tr) @ np.asarray(P, dtype=np.float64) @ Tr


def lidar_to_camera(Q: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Velodyne-frame poses or transforms (..., 4, 4) → camera frame: ``Tr · Q · Tr⁻¹``."""
    return Tr @ np.asarray(Q, dtype=np.float64) @ np.linalg.inv(Tr)


def frame_to_frame(Q: np.ndarray) -> np.ndarray:
    """Labels ``T_{i,i+1} = Q_{i+1}⁻¹ · Q_i`` for consecutive poses: (N, 4, 4) → (N-1, 4, 4).

    Works in whichever frame the poses are (velodyne ``Q`` or camera ``P``); the label is then
    in that frame.
    """
    Q = np.asarray(Q, dtype=np.float64)
    return np.linalg.inv(Q[1:]) @ Q[:-1]


def ego_motion(Q: np.ndarray) -> np.ndarray:
    """Ego-motion ``M_{i,i+1} = Q_i⁻¹ · Q_{i+1}`` (pose of frame i+1 seen from frame i)."""
    Q = np.asarray(Q, dtype=np.float64)
    return np.linalg.inv(Q[:-1]) @ Q[1:]


def integrate(T: np.ndarray, Q0: np.ndarray | None = None) -> np.ndarray:
    """Poses from frame-to-frame labels: ``Q_{i+1} = Q_i · T_{i,i+1}⁻¹``; (N-1,4,4) → (N,4,4)."""
    T = np.asarray(T, dtype=np.float64)
    steps = np.linalg.inv(T)
    Q = np.empty((len(T) + 1, 4, 4))
    Q[0] = np.eye(4) if Q0 is None else Q0
    for i, step in enumerate(steps):
        Q[i + 1] = Q[i] @ step
    return Q


def residual(T_gt: np.ndarray, predictions: list[np.ndarray]) -> np.ndarray:
    """Hierarchical residual ``R_k = T_gt · (T̂_k ⋯ T̂_1)⁻¹`` after the given predictions.

    Batched over leading axes; ``predictions`` are ``[T̂_1, …, T̂_k]`` in order.
    """
    R = np.asarray(T_gt, dtype=np.float64)
    for T_hat in predictions:
        R = R @ np.linalg.inv(T_hat)
    return R


def relative_errors(
    T_gt: np.ndarray, T_est: np.ndarray | None = None, *, M_est: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Frame-to-frame errors ``(rte_m, rre_deg)`` of estimated labels against the true ones.

    ``T_gt`` and ``T_est`` are (..., 4, 4) labels ``T_{i,i+1}`` (each maps a point of frame i
    into frame i+1), both expressed in one frame: velodyne for kittiodom's labels, camera-0 for
    labels of KITTI pose files (``frame_to_frame(P)``). The error transform is
    ``E = T_gt · T_est⁻¹ = M⁻¹ · M̂`` with ``M = T⁻¹`` the ego-motion (:func:`ego_motion`): the
    estimated pose of frame i+1 (relative to frame i) seen from its true pose, the identity for
    a perfect estimate. Returned, batched over the leading axes:

    - ``rte_m``: ``‖translation(E)‖``, metres (in frame i+1);
    - ``rre_deg``: rotation angle of ``E``, ``acos((trace(R) − 1) / 2)`` (the devkit's), degrees.

    ``T_est`` is inverted with ``Rᵀ`` (:func:`kittiodom.transforms.inverse`): it must be rigid.
    ``M_est`` may be given instead: the estimated ego-motion ``M̂ = T_est⁻¹`` itself (for
    estimated poses ``Q̂``, ``Q̂_i⁻¹ · Q̂_{i+1}``), used as it is.
    """
    if (T_est is None) == (M_est is None):
        raise TypeError("relative_errors: give T_est or M_est, not both")
    motion = inverse(T_est) if M_est is None else M_est
    E = np.asarray(T_gt, dtype=np.float64) @ motion
    return translation_norm(E), np.degrees(rotation_angle(E))
