"""Summary statistics of a scan, used to compare simulated scans with real KITTI ones."""

from __future__ import annotations

import numpy as np

GROUND_DISTANCE = 0.2
"""Points within this distance (m) of the RANSAC ground plane count as ground."""


def ground_fraction(xyz: np.ndarray, seed: int = 0) -> float:
    """Share of points within :data:`GROUND_DISTANCE` of the dominant plane below the sensor.

    The plane is fitted with Open3D's RANSAC to the points below the sensor (z < −1 m), so the
    same rule applies to real and simulated scans, which need no labels.
    """
    import open3d as o3d

    low = xyz[xyz[:, 2] < -1.0]
    if len(low) < 3:
        return 0.0
    o3d.utility.random.seed(seed)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(low.astype(np.float64)))
    plane, _ = cloud.segment_plane(GROUND_DISTANCE, 3, 300)
    a, b, c, d = plane
    dist = np.abs(xyz.astype(np.float64) @ np.array([a, b, c]) + d) / np.linalg.norm([a, b, c])
    return float(np.mean(dist < GROUND_DISTANCE))


def scan_statistics(points: np.ndarray) -> dict[str, float]:
    """Statistics of one (N, 4) scan in the velodyne frame (ranges in m, angles in degrees)."""
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    r = np.linalg.norm(xyz, axis=1)
    elevation = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(r, 1e-9), -1, 1)))
    return {
        "points": float(len(points)),
        "median_range": float(np.median(r)),
        "p90_range": float(np.percentile(r, 90)),
        "beyond_50m": float(np.mean(r > 50.0)),
        "elevation_min": float(elevation.min()),
        "elevation_max": float(elevation.max()),
        "mean_reflectance": float(np.mean(points[:, 3])),
        "ground_fraction": ground_fraction(xyz),
    }


def mean_statistics(scans: list[np.ndarray]) -> dict[str, float]:
    """Per-key mean of :func:`scan_statistics` over scans."""
    stats = [scan_statistics(s) for s in scans]
    return {k: float(np.mean([s[k] for s in stats])) for k in stats[0]}
