"""Rigid transforms as 4x4 homogeneous float64 matrices (batched over leading axes).

The 6-vector is ``[alpha, beta, gamma, tx, ty, tz]``: extrinsic x-y-z Euler angles in
radians (scipy's ``Rotation.as_euler("xyz")``) followed by the translation in metres, both
in the frame the transform is expressed in (see ``docs/conventions.md``).
"""

from __future__ import annotations

import numpy as np

RIGID_TOLERANCE = 1e-3
"""Largest |RᵀR − I| entry accepted as a rotation (KITTI files keep ~7 significant digits)."""


def identity(n: int | None = None) -> np.ndarray:
    """One 4x4 identity, or ``n`` of them stacked as (n, 4, 4)."""
    if n is None:
        return np.eye(4)
    return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()


def from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build (..., 4, 4) transforms from rotations (..., 3, 3) and translations (..., 3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4), using Rᵀ (exact for orthonormal R)."""
    T = np.asarray(T, dtype=np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    t = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    return from_rt(R, t)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of (..., 3, 3) or (..., 4, 4) matrices.

    ``acos(clamp((trace(R) - 1) / 2, -1, 1))``, the devkit's formula.
    """
    R = np.asarray(R, dtype=np.float64)
    d = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def translation_norm(T: np.ndarray) -> np.ndarray:
    """Euclidean norm in metres of the translation of (..., 4, 4) transforms."""
    T = np.asarray(T, dtype=np.float64)
    return np.sqrt(np.sum(T[..., :3, 3] ** 2, axis=-1))


def rigidity_error(T: np.ndarray) -> np.ndarray:
    """Largest |RᵀR − I| entry per transform; ``inf`` where det(R) <= 0 or values are not finite."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(R)
    bad = ~np.isfinite(T).all(axis=(-1, -2)) | (det <= 0)
    return np.where(bad, np.inf, err)


def is_rigid(T: np.ndarray, tol: float = RIGID_TOLERANCE) -> np.ndarray:
    """True where ``T`` is a finite rigid transform (orthonormal R with det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    last_row_ok = np.all(np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) < 1e-9, axis=-1)
    return (rigidity_error(T) < tol) & last_row_ok


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """``T`` (…, 4, 4) with each rotation block replaced by the nearest rotation (Frobenius norm).

    The projection ``U · diag(1, 1, det(U Vᵀ)) · Vᵀ`` of the SVD ``R = U Σ Vᵀ``: a pose file's
    rounded numbers (``%.4f``) leave blocks a little off orthonormal, which angle formulas read as
    rotation. Translations are kept; a block that is already a rotation is returned unchanged up
    to float64 rounding.
    """
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    T[..., :3, :3] = U @ Vt
    return T


def to_vector(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) transforms → (..., 6) vectors ``[alpha, beta, gamma, tx, ty, tz]``."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, dtype=np.float64)
    flat = T.reshape(-1, 4, 4)
    angles = Rotation.from_matrix(flat[:, :3, :3]).as_euler("xyz")
    out = np.concatenate([angles, flat[:, :3, 3]], axis=1)
    return out.reshape(T.shape[:-2] + (6,))


def from_vector(v: np.ndarray) -> np.ndarray:
    """(..., 6) vectors ``[alpha, beta, gamma, tx, ty, tz]`` → (..., 4, 4) transforms."""
    from scipy.spatial.transform import Rotation

    v = np.asarray(v, dtype=np.float64)
    flat = v.reshape(-1, 6)
    R = Rotation.from_euler("xyz", flat[:, :3]).as_matrix()
    return from_rt(R, flat[:, 3:]).reshape(v.shape[:-1] + (4, 4))


def mean_transform(T: np.ndarray) -> np.ndarray:
    """Mean of rigid transforms (K, 4, 4): the chordal L2 mean rotation (scipy's
    ``Rotation.mean``, the rotation nearest the mean of the matrices) and the mean translation.

    Meant for estimates of one motion that scatter by little (a few degrees at most).
    """
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    return from_rt(Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix(), T[:, :3, 3].mean(axis=0))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one 4x4 transform to (N, 3+) points; extra columns (reflectance) are kept."""
    points = np.asarray(points)
    out = points.copy()
    xyz = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    out[:, :3] = xyz.astype(points.dtype, copy=False)
    return out
