"""The road plane under the sensor and the tilt between two scans that it gives (pitch and roll).

A scan's road plane is fitted to its ground points (Patchwork++'s, velodyne frame: x forward,
y left, z up, metres) inside a strip along the sensor: ``min_range ≤ √(x² + y²) ≤ max_range``
and ``|y| ≤ half_width``. Kerbs, pavements and sloping verges lie outside the strip, so the fit
sees the road. :func:`level_rotation` is the smallest rotation that turns the plane's normal to
+z; two scans' levelling rotations give the tilt between them, and :func:`with_ground_tilt`
puts that tilt into an estimated frame-to-frame rotation in place of the estimate's own, keeping
its yaw: the split of LeGO-LOAM (Shan and Englot, 2018), which takes roll and pitch from the
ground and yaw from the rest of the scene.

The fit is written here, not taken from Open3D's ``segment_plane``: that is RANSAC, random
from call to call and made to find one plane among clutter, whereas the strip holds one plane
and the estimators must be reproducible. A least-squares plane (an SVD) refitted a few times
to the points within three robust standard deviations of it is deterministic and exact for
noise-free points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from kittiodom.errors import InputError


@dataclass(frozen=True)
class GroundPlaneConfig:
    """Where the road plane is fitted and when its tilt is trusted."""

    min_range: float = 3.0
    """Nearest ground point used, metres from the sensor (horizontally)."""
    max_range: float = 40.0
    """Farthest ground point used, metres."""
    half_width: float = 5.0
    """Half-width of the strip along the sensor's x axis, metres (a lane and a half each side)."""
    min_points: int = 50
    """Fewer ground points in the strip than this: no plane."""
    refits: int = 3
    """Refits to the inliers after the first fit."""
    max_tilt: float = 1.0
    """Largest tilt between two scans' planes (degrees) taken as the sensor's; a larger one (a
    crest, a junction, a car on the road) leaves the estimate's own rotation in place."""

    def __post_init__(self) -> None:
        if not 0 <= self.min_range < self.max_range or self.half_width <= 0 or self.max_tilt <= 0:
            raise InputError("ground plane: need 0 ≤ min_range < max_range and positive half_width and max_tilt")
        if self.min_points < 3 or self.refits < 0:
            raise InputError("ground plane: min_points must be at least 3 and refits non-negative")


def fit_plane(points: np.ndarray, refits: int = 3) -> tuple[np.ndarray, float] | None:
    """Unit normal ``n`` (pointing up, ``n_z > 0``) and offset ``d`` of the plane ``n·p = d``
    through (N, 3) points, by least squares refitted ``refits`` times to the points within
    ``max(5 cm, 3 MAD-standard-deviations)`` of it; None for fewer than 3 points or a
    degenerate (collinear) set."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    inliers = np.ones(len(p), dtype=bool)
    normal, centre = None, None
    for _ in range(refits + 1):
        if np.count_nonzero(inliers) < 3:
            break
        q = p[inliers]
        centre = q.mean(axis=0)
        _, s, vt = np.linalg.svd(q - centre, full_matrices=False)
        if s[1] <= 1e-9 * max(s[0], 1e-12):
            return None
        normal = vt[2] if vt[2, 2] >= 0 else -vt[2]
        distance = np.abs((p - centre) @ normal)
        spread = 1.4826 * np.median(distance[inliers])
        inliers = distance <= max(0.05, 3.0 * spread)
    if normal is None:
        return None
    return normal, float(normal @ centre)


def road_plane(ground: np.ndarray, config: GroundPlaneConfig | None = None) -> tuple[np.ndarray, float] | None:
    """The plane (normal, offset) fitted to the (N, 3+) ground points inside the strip of
    ``config``; None when the strip holds fewer than ``min_points``."""
    c = config or GroundPlaneConfig()
    g = np.asarray(ground)[:, :3]
    r = np.hypot(g[:, 0], g[:, 1])
    strip = g[(r >= c.min_range) & (r <= c.max_range) & (np.abs(g[:, 1]) <= c.half_width)]
    if len(strip) < c.min_points:
        return None
    return fit_plane(strip, c.refits)


def level_rotation(normal: np.ndarray) -> np.ndarray:
    """The smallest rotation (3x3) taking the unit ``normal`` to +z: it levels the scan."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    axis = np.cross(n, [0.0, 0.0, 1.0])
    sin = np.linalg.norm(axis)
    if sin < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / sin * np.arctan2(sin, n[2])).as_matrix()


def with_ground_tilt(
    T: np.ndarray, level_source: np.ndarray, level_target: np.ndarray, max_tilt: float = 1.0
) -> tuple[np.ndarray, bool]:
    """The frame-to-frame motion ``T`` (4x4, source → target, velodyne frame) with its roll and
    pitch replaced by the tilt between the two levelled scans.

    In the levelled frames ``T``'s rotation becomes ``L_t R L_sᵀ``; its yaw ψ is kept and the
    rotation rebuilt as ``L_tᵀ R_z(ψ) L_s``, whose tilt is the planes' own. The translation is
    ``T``'s. Returns ``(T', True)``, or ``(T, False)`` when the planes tilt by more than
    ``max_tilt`` degrees against each other.
    """
    Ls, Lt = np.asarray(level_source, np.float64), np.asarray(level_target, np.float64)
    tilt = np.degrees(Rotation.from_matrix(Lt.T @ Ls).magnitude())
    if tilt > max_tilt:
        return T, False
    levelled = Lt @ T[:3, :3] @ Ls.T
    yaw = np.arctan2(levelled[1, 0], levelled[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = Lt.T @ Rz @ Ls
    return out, True
