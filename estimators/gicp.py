"""``small-gicp``: the ``small-gicp`` package's registration (``small_gicp.align``): GICP, VGICP, ICP, plane ICP.

Pairwise, the way small_gicp's own KITTI example (``src/example/kitti_odometry.py``, scan to scan)
runs it: each scan is downsampled and given covariances and normals once
(``small_gicp.preprocess_points``: voxel grid of ``downsampling_resolution``, ``num_neighbors``
nearest neighbours, a KD-tree), then consecutive scans are aligned with
``small_gicp.align(target, source, target_tree, init_T_target_source=...)`` started from the
previous pair's estimate (constant velocity). VGICP aligns the source to a
``small_gicp.GaussianVoxelMap`` of the target (voxel ``voxel_resolution``).

small_gicp's ``T_target_source`` maps source points into the target frame, which for source =
frame i and target = frame i+1 is the label ``T_{i,i+1}`` of ``docs/conventions.md``: it is
returned as is. The defaults are small_gicp's own (those of ``align``, ``preprocess_points`` and
its KITTI example); ``num_threads=1`` (its default) is deterministic, while more threads make its
voxel-grid downsampling vary slightly from run to run (small_gicp's documentation).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from kittiodom.config import MAX_ITERATIONS, MAX_THREADS
from kittiodom.estimators.base import Estimator, Field, Registration, configuration, require_points


@configuration
class SmallGICPConfig:
    """small_gicp settings (defaults: small_gicp's own), metres."""

    registration_type: Literal["GICP", "VGICP", "ICP", "PLANE_ICP"] = "GICP"
    """small_gicp's registration: generalized ICP, voxelized GICP, point-to-point or point-to-plane ICP."""
    downsampling_resolution: float = Field(0.25, ge=0.01, le=10)
    """Voxel-grid downsampling of every scan, metres (below 1 cm small_gicp's voxel coordinates overflow
    and the alignment is wrong without an error)."""
    num_neighbors: int = Field(10, ge=5, le=1000)
    """Nearest neighbours of the covariance and normal estimation (small_gicp needs at least 5)."""
    voxel_resolution: float = Field(1.0, ge=0.01, le=10)
    """Voxel of the target's Gaussian voxel map (VGICP only), metres."""
    max_correspondence_distance: float = Field(1.0, gt=0, le=100)
    """Pairs farther apart than this (metres) are not matched."""
    max_iterations: int = Field(20, ge=1, le=MAX_ITERATIONS)
    """Most optimizer iterations per pair."""
    rotation_epsilon: float = Field(0.1 * np.pi / 180.0, gt=0)
    """Convergence: rotation change below this (radians)."""
    translation_epsilon: float = Field(1e-3, gt=0)
    """Convergence: translation change below this (metres)."""
    num_threads: int = Field(1, ge=1, le=MAX_THREADS)
    """Threads of preprocessing and alignment; 1 is bit-for-bit deterministic."""
    init: Literal["constant-velocity", "identity"] = "constant-velocity"
    """Initial guess within a sequence: the previous estimate (small_gicp's KITTI example), or no motion."""


@dataclass(frozen=True)
class GICPInput:
    """A preprocessed scan: small_gicp's downsampled ``PointCloud`` (covariances, normals) and its ``KdTree``."""

    cloud: Any
    tree: Any

    def __len__(self) -> int:
        return int(self.cloud.size())


class SmallGICPEstimator(Estimator):
    """Pairwise small_gicp; ``register`` returns ``T`` mapping source points onto the target."""

    name = "small-gicp"
    description = "small_gicp's GICP / VGICP / ICP between consecutive scans (registration_type)"
    Config = SmallGICPConfig

    def preprocess(self, points: np.ndarray) -> GICPInput:
        """(N, 3+) velodyne points → a :class:`GICPInput` (``small_gicp.preprocess_points``)."""
        import small_gicp

        c = self.config
        xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
        cloud, tree = small_gicp.preprocess_points(xyz, downsampling_resolution=c.downsampling_resolution,
                                                   num_neighbors=c.num_neighbors, num_threads=c.num_threads)
        require_points(int(cloud.size()), "points left after small_gicp's downsampling",
                       f"downsampling_resolution={c.downsampling_resolution}")
        return GICPInput(cloud, tree)

    def _input(self, value: Any) -> GICPInput:
        return value if isinstance(value, GICPInput) else self.preprocess(value)

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> Registration:
        """``T`` (4x4, velodyne frame) with ``x_target ≈ T · x_source``; ``fitness`` = inlier share of the source.

        ``source``/``target`` are outputs of :meth:`preprocess` or raw (N, 3+) point arrays.
        """
        import small_gicp

        t0 = time.perf_counter()
        c = self.config
        src, tgt = self._input(source), self._input(target)
        guess = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
        common = dict(init_T_target_source=guess, max_correspondence_distance=c.max_correspondence_distance,
                      num_threads=c.num_threads, max_iterations=c.max_iterations,
                      rotation_epsilon=c.rotation_epsilon, translation_epsilon=c.translation_epsilon)
        if c.registration_type == "VGICP":
            voxels = small_gicp.GaussianVoxelMap(c.voxel_resolution)
            voxels.insert(tgt.cloud)
            result = small_gicp.align(voxels, src.cloud, **common)
        else:
            result = small_gicp.align(tgt.cloud, src.cloud, tgt.tree, registration_type=c.registration_type, **common)
        inliers = int(result.num_inliers)
        require_points(inliers, f"small_gicp inliers within {c.max_correspondence_distance} m",
                       "raise max_correspondence_distance or give --init")
        if not result.converged:
            raise ValueError(f"small_gicp did not converge in max_iterations={c.max_iterations} (its last update "
                             "was above rotation_epsilon / translation_epsilon): raise max_iterations")
        return Registration(np.asarray(result.T_target_source), fitness=inliers / len(src),
                            seconds=time.perf_counter() - t0,
                            info={"converged": bool(result.converged), "iterations": int(result.iterations),
                                  "inliers": inliers, "error": float(result.error)})

    def initial_guess(self) -> np.ndarray | None:
        """The previous pair's estimate (``init=constant-velocity``) or none."""
        last = self.last_registration
        if self.config.init == "constant-velocity" and last is not None:
            return last.transformation
        return None
