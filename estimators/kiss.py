"""``kiss-icp``: the ``kiss-icp`` package's odometry pipeline (``kiss_icp.kiss_icp.KissICP``).

KISS-ICP keeps a local voxel map, an adaptive correspondence threshold and a constant-velocity
prediction; this wrapper only feeds it scans and turns its poses into labels. It returns LiDAR
poses ``Q_i`` (the first registered frame at the identity), hence
``T_{i,i+1} = Q_{i+1}⁻¹ · Q_i`` (``docs/conventions.md``).

KITTI specifics, as in kiss-icp's own KITTI loader: ``correct_scan`` applies kiss-icp's KITTI
scan correction (``_correct_kitti_scan``: the HDL-64E vertical-angle fix of 0.22°) to each scan.
kiss-icp's loader hands KITTI scans over without per-point times, so it does not deskew them
(KITTI's odometry scans are already motion-compensated); ``deskew=true`` enables kiss-icp's
motion compensation with per-point times taken from the azimuth of each point, for a sensor
spinning clockwise seen from above and starting behind it: ``t = (π − atan2(y, x)) / 2π``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from kittiodom.estimators.base import Estimator, Frame

from kittiodom.errors import InputError
from kittiodom.transforms import inverse


@dataclass
class KissConfig:
    """kiss-icp settings (its defaults, see ``kiss_icp.config.config``), metres."""

    max_range: float = 100.0
    min_range: float = 0.0
    deskew: bool = False
    """Motion-compensate each scan with kiss-icp, per-point times from the azimuth (see module doc)."""
    correct_scan: bool = True
    """Apply kiss-icp's KITTI scan correction (vertical angle) to every scan, as kiss-icp does on KITTI."""
    voxel_size: float | None = None
    """Map voxel size; ``None``: kiss-icp's rule ``max_range / 100``."""
    max_points_per_voxel: int = 20
    initial_threshold: float = 2.0
    min_motion_th: float = 0.1
    max_num_iterations: int = 500
    convergence_criterion: float = 0.0001
    max_num_threads: int = 0
    """0: kiss-icp picks the number of threads."""

    def __post_init__(self) -> None:
        if not (0 <= self.min_range < self.max_range):
            raise InputError(f"kiss-icp: need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")
        if self.voxel_size is not None and not self.voxel_size > 0:
            raise InputError(f"kiss-icp: voxel_size must be positive, got {self.voxel_size}")
        if self.max_points_per_voxel < 1 or self.max_num_iterations < 1 or self.max_num_threads < 0:
            raise InputError("kiss-icp: max_points_per_voxel and max_num_iterations must be >= 1, max_num_threads >= 0")


def kiss_config(config: KissConfig) -> Any:
    """The ``kiss_icp.config.KISSConfig`` for our :class:`KissConfig` (voxel size resolved as kiss-icp does)."""
    from kiss_icp.config import KISSConfig

    kc = KISSConfig()
    kc.data.max_range = float(config.max_range)
    kc.data.min_range = float(config.min_range)
    kc.data.deskew = bool(config.deskew)
    kc.mapping.voxel_size = float(config.voxel_size) if config.voxel_size else float(config.max_range / 100.0)
    kc.mapping.max_points_per_voxel = int(config.max_points_per_voxel)
    kc.adaptive_threshold.initial_threshold = float(config.initial_threshold)
    kc.adaptive_threshold.min_motion_th = float(config.min_motion_th)
    kc.registration.max_num_iterations = int(config.max_num_iterations)
    kc.registration.convergence_criterion = float(config.convergence_criterion)
    kc.registration.max_num_threads = int(config.max_num_threads)
    return kc


def correct_kitti_scan(xyz: np.ndarray) -> np.ndarray:
    """kiss-icp's KITTI scan correction of (N, 3) float64 points."""
    from kiss_icp.pybind import kiss_icp_pybind

    return np.asarray(kiss_icp_pybind._correct_kitti_scan(kiss_icp_pybind._Vector3dVector(xyz)))


def azimuth_times(xyz: np.ndarray) -> np.ndarray:
    """Per-point times in [0, 1] of one sweep from the azimuth (clockwise spin starting behind)."""
    return (np.pi - np.arctan2(xyz[:, 1], xyz[:, 0])) / (2.0 * np.pi)


def orthonormalized(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation replaced by the nearest rotation matrix (SVD projection)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    out = T.copy()
    out[:3, :3] = R
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


class KissICPEstimator(Estimator):
    """Stateful: :meth:`step` feeds the kiss-icp pipeline; :meth:`register` runs a fresh one on two scans."""

    name = "kiss-icp"
    description = "the kiss-icp pipeline (adaptive threshold, local voxel map, constant-velocity prediction)"
    Config = KissConfig
    input_kind = "raw"

    def __init__(self, config: KissConfig | None = None):
        super().__init__(config)
        self._kiss_config = None
        self.pipeline: Any = None
        self.last_info: dict[str, Any] = {}

    def new_pipeline(self) -> Any:
        """A fresh ``kiss_icp.kiss_icp.KissICP`` with this estimator's settings."""
        from kiss_icp.kiss_icp import KissICP

        if self._kiss_config is None:
            self._kiss_config = kiss_config(self.config)
        return KissICP(config=self._kiss_config)

    def preprocess(self, points: np.ndarray) -> np.ndarray:
        """(N, 3+) velodyne points → (N, 3) float64, KITTI-corrected when ``correct_scan``."""
        xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
        return correct_kitti_scan(xyz) if self.config.correct_scan else xyz

    def _times(self, xyz: np.ndarray) -> np.ndarray:
        return azimuth_times(xyz) if self.config.deskew else np.zeros(0)

    def reset(self) -> None:
        super().reset()
        self.pipeline = None

    def step(self, frame: Frame) -> np.ndarray | None:
        """Register ``frame`` into the map; ``T_{prev,this} = Q_this⁻¹ · Q_prev``, ``None`` first."""
        xyz = self.preprocess(frame.points)
        first = self.pipeline is None
        if first:
            self.pipeline = self.new_pipeline()
        previous = self.pipeline.last_pose.copy()
        self.pipeline.register_frame(xyz, self._times(xyz))
        if first:
            return None
        T = inverse(self.pipeline.last_pose) @ previous
        self._last_T = T
        return T

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> np.ndarray:
        """``T`` mapping ``source`` onto ``target`` with a fresh pipeline (source first, at the identity).

        ``init`` (a guess of ``T``) becomes kiss-icp's motion prediction for the second scan.
        """
        source = np.ascontiguousarray(np.asarray(source)[:, :3], dtype=np.float64)
        target = np.ascontiguousarray(np.asarray(target)[:, :3], dtype=np.float64)
        pipeline = self.new_pipeline()
        pipeline.register_frame(source, self._times(source))
        if init is not None:
            # Sophus (inside kiss-icp) aborts the process on a rotation that is not orthonormal to
            # machine precision, as KITTI's 7-digit poses are not: project onto SO(3) first
            pipeline.last_delta = inverse(orthonormalized(np.asarray(init, dtype=np.float64)))
        pipeline.register_frame(target, self._times(target))
        return inverse(pipeline.last_pose)
