"""The road plane under the sensor and the tilt between two scans that it gives (pitch and roll).

A scan's road plane is fitted to its ground points (Patchwork++'s, velodyne frame: x forward,
y left, z up, metres) inside a strip along the sensor: ``min_range ≤ √(x² + y²) ≤ max_range``
and ``|y| ≤ half_width``. Most kerbs, pavements and sloping verges lie outside the strip, and a
first fit to the lane under the sensor decides which of the strip's points are road
(:func:`road_plane`). :func:`level_rotation` is the smallest rotation that turns the plane's
normal to +z; two scans' levelling rotations give the tilt between them, and :func:`with_ground_tilt`
puts that tilt into an estimated frame-to-frame rotation in place of the estimate's own, keeping
its yaw: the split of LeGO-LOAM (Shan and Englot, 2018), which takes roll and pitch from the
ground and yaw from the rest of the scene (here the translation is left to the estimate).

The fit is written here, not taken from Open3D's ``segment_plane``: that is RANSAC, random
from call to call, whereas the estimators must be reproducible, and the lane under the sensor
already says which plane is the road. Least-squares planes (SVDs) refitted to their inliers are
deterministic and exact for noise-free points.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from kittiodom.config import Field, configuration


@configuration
class GroundPlaneConfig:
    """Where the road plane is fitted (velodyne frame, metres) and what counts as a plane."""

    min_range: float = Field(3.0, ge=0)
    """Nearest ground point used, metres from the sensor (horizontally)."""
    max_range: float = Field(40.0, gt=0)
    """Farthest ground point used, metres."""
    half_width: float = Field(5.0, gt=0)
    """Half-width of the strip along the sensor's x axis, metres (a lane and a half each side)."""
    seed_half_width: float = Field(2.0, gt=0)
    """Half-width of the lane under the sensor that the first fit uses, metres: the sensor drives
    on the road, so these points are road, whatever lies beside it."""
    band: float = Field(0.05, gt=0)
    """Points of the strip within this distance (metres) of the lane's plane are the road."""
    min_points: int = Field(50, ge=3)
    """Fewer ground points in the lane or the strip than this: no plane."""
    refits: int = Field(3, ge=0)
    """Refits to the road points after the first fit."""
    max_normal_angle: float = Field(10.0, gt=0, lt=90)
    """A plane whose normal is further than this from the sensor's z axis (degrees) is refused:
    the sensor sits level on the road to a few degrees, so such a plane is a bad fit."""

    def __post_init__(self) -> None:
        if self.min_range >= self.max_range:
            raise ValueError(f"ground plane: need min_range < max_range, got {self.min_range} and {self.max_range}")
        if self.seed_half_width > self.half_width:
            raise ValueError("ground plane: need seed_half_width ≤ half_width")


def fit_plane(points: np.ndarray, refits: int = 3, band: float | None = None) -> tuple[np.ndarray, float] | None:
    """Unit normal ``n`` (``n_z ≥ 0``) and offset ``d`` (metres) of the plane ``n·p = d`` through
    (N, 3) points, by least squares, refitted ``refits`` times to the points within ``band``
    metres of the last fit (default: ``max(5 cm, 3 robust standard deviations)``). None for
    fewer than 3 finite points or a set without a plane (collinear: the second direction's spread
    below 1e-3 of the first's)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    inliers = np.ones(len(p), dtype=bool)
    normal, centre = None, None
    for _ in range(refits + 1):
        if np.count_nonzero(inliers) < 3:
            break
        q = p[inliers]
        centre = q.mean(axis=0)
        _, s, vt = np.linalg.svd(q - centre, full_matrices=False)
        if s[1] <= 1e-3 * s[0]:
            return None
        normal = vt[2] if vt[2, 2] >= 0 else -vt[2]
        distance = np.abs((p - centre) @ normal)
        threshold = band if band is not None else max(0.05, 3.0 * 1.4826 * np.median(distance[inliers]))
        inliers = distance <= threshold
    if normal is None:
        return None
    return normal, float(normal @ centre)


def road_plane(ground: np.ndarray, config: GroundPlaneConfig | None = None) -> tuple[np.ndarray, float] | None:
    """The road plane (normal, offset in metres; velodyne frame) of a scan's (N, 3+) ground points.

    A first, trimmed fit to the lane under the sensor (``|y| ≤ seed_half_width``) picks the road;
    the plane is then refitted to the strip's points within ``band`` of it, so that a pavement or
    verge beside the road does not tilt it. None when the lane or the strip holds fewer than
    ``min_points``, or the normal lies more than ``max_normal_angle`` from z.
    """
    c = config or GroundPlaneConfig()
    g = np.asarray(ground, dtype=np.float64)[:, :3]
    g = g[np.isfinite(g).all(axis=1)]
    r = np.hypot(g[:, 0], g[:, 1])
    strip = g[(r >= c.min_range) & (r <= c.max_range) & (np.abs(g[:, 1]) <= c.half_width)]
    lane = strip[np.abs(strip[:, 1]) <= c.seed_half_width]
    if len(lane) < c.min_points:
        return None
    seed = fit_plane(lane, c.refits)
    if seed is None:
        return None
    road = strip[np.abs(strip @ seed[0] - seed[1]) <= c.band]
    plane = fit_plane(road, c.refits, band=c.band) if len(road) >= c.min_points else None
    if plane is None or np.degrees(np.arccos(min(1.0, plane[0][2]))) > c.max_normal_angle:
        return None
    return plane


def level_rotation(normal: np.ndarray) -> np.ndarray:
    """The smallest rotation (3x3) taking the upward unit ``normal`` (``n_z > 0``) to +z: it levels the scan."""
    n = np.asarray(normal, dtype=np.float64)
    length = np.linalg.norm(n)
    if not np.isfinite(length) or length == 0 or n[2] <= 0:
        raise ValueError(f"a road normal must point up, got {n}")
    n = n / length
    axis = np.cross(n, [0.0, 0.0, 1.0])
    sin = np.linalg.norm(axis)
    if sin < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / sin * np.arctan2(sin, n[2])).as_matrix()


def with_ground_tilt(
    T: np.ndarray, level_source: np.ndarray, level_target: np.ndarray, max_tilt: float
) -> tuple[np.ndarray, bool]:
    """The frame-to-frame motion ``T`` (4x4, source → target, velodyne frame) with its roll and
    pitch replaced by the tilt between the two levelled scans.

    ``level_source`` and ``level_target`` are the scans' :func:`level_rotation`. In the levelled
    frames ``T``'s rotation becomes ``L_t R L_sᵀ``; its yaw ψ (about the levelled z) is kept and
    the rotation rebuilt as ``L_tᵀ R_z(ψ) L_s``, which carries the source's road normal onto the
    target's. The translation is ``T``'s. Returns ``(T', True)``, or ``(T, False)`` when the two
    levelling rotations differ by more than ``max_tilt`` degrees.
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
