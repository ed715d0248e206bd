"""``genz-icp``: the ``genz-icp`` package's odometry pipeline (``genz_icp.genz_icp.GenZICP``).

GenZ-ICP (Lee, Lim and Han, RA-L 2024) is KISS-ICP's pipeline with a degeneracy-robust
registration: each correspondence is weighted between point-to-plane and point-to-point by the
planarity of its neighbourhood. This wrapper only feeds it scans and turns its poses into labels:
like kiss-icp it returns LiDAR poses ``Q_i`` (the first frame at the identity), hence
``T_{i,i+1} = Q_{i+1}⁻¹ · Q_i`` (``docs/conventions.md``). It is a sequence pipeline
(``pairwise = False``): each estimate depends on the local map of the scans before.

The defaults are genz-icp's own preset for KITTI (``genz_icp/config/pretuned/kitti.yaml``,
:data:`KITTI_PRESET`) over its pydantic models (``genz_icp.config.config``) for the fields the
preset leaves out; the ``GenZConfig`` handed to the pipeline is built by genz-icp's models.
``correct_scan`` applies genz-icp's KITTI scan correction (``_correct_kitti_scan``, the HDL-64E
vertical-angle fix), as its own KITTI loader does. ``deskew=true`` uses per-point times from the
azimuth (:func:`kittiodom.estimators.kiss.azimuth_times`), as for kiss-icp.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from genz_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig

from kittiodom.config import MAX_ITERATIONS
from kittiodom.estimators.base import Estimator, Field, Frame, Registration, configuration, require_points
from kittiodom.estimators.kiss import MIN_INITIAL_THRESHOLD, MIN_VOXEL_SIZE, azimuth_times, scan_xyz
from kittiodom.transforms import inverse

KITTI_PRESET: dict[str, Any] = {
    "deskew": False, "max_range": 100.0, "min_range": 5.0,
    "voxel_size": 0.6, "desired_num_voxelized_points": 3000, "planarity_threshold": 0.18, "max_points_per_voxel": 3,
    "initial_threshold": 2.0, "min_motion_th": 0.1,
    "max_num_iterations": 100, "convergence_criterion": 0.0001,
}
"""genz-icp 0.3.2's ``config/pretuned/kitti.yaml`` (flattened; ``tests/test_systems.py`` compares them)."""

_DATA, _MAPPING, _REGISTRATION, _THRESHOLD = DataConfig(), MappingConfig(), RegistrationConfig(), AdaptiveThresholdConfig()

SECTIONS: dict[str, tuple[str, ...]] = {
    "data": ("max_range", "min_range", "deskew"),
    "mapping": ("voxel_size", "map_cleanup_radius", "desired_num_voxelized_points", "planarity_threshold",
                "max_points_per_voxel"),
    "registration": ("max_num_iterations", "convergence_criterion"),
    "adaptive_threshold": ("initial_threshold", "min_motion_th"),
}
"""Where each parameter lives in ``genz_icp.config.GenZConfig`` (those its pipeline reads)."""


@configuration
class GenZConfig:
    """genz-icp settings (defaults: its KITTI preset), metres."""

    max_range: float = Field(KITTI_PRESET["max_range"], gt=0, le=1000)
    """Points farther than this from the sensor are dropped, metres."""
    min_range: float = Field(KITTI_PRESET["min_range"], ge=0)
    """Points nearer than this are dropped, metres (below ``max_range``)."""
    deskew: bool = KITTI_PRESET["deskew"]
    """Motion-compensate each scan, per-point times from the azimuth (KITTI's scans already are)."""
    correct_scan: bool = True
    """Apply genz-icp's KITTI scan correction (vertical angle) to every scan, as its KITTI loader does."""
    voxel_size: float = Field(KITTI_PRESET["voxel_size"], ge=MIN_VOXEL_SIZE, le=10)
    """Map voxel size, metres (at least 0.25, as for kiss-icp: correspondences are searched in neighbouring voxels)."""
    map_cleanup_radius: float = Field(_MAPPING.map_cleanup_radius, gt=0)
    """Map voxels farther than this from the sensor are dropped, metres."""
    desired_num_voxelized_points: int = Field(KITTI_PRESET["desired_num_voxelized_points"], ge=1, le=1_000_000)
    """Target number of points of the adaptively voxelized scan."""
    planarity_threshold: float = Field(KITTI_PRESET["planarity_threshold"], gt=0)
    """Neighbourhoods flatter than this count as planar (point-to-plane), the rest point-to-point."""
    max_points_per_voxel: int = Field(KITTI_PRESET["max_points_per_voxel"], ge=1, le=1000)
    """Points kept per map voxel."""
    initial_threshold: float = Field(KITTI_PRESET["initial_threshold"], ge=MIN_INITIAL_THRESHOLD, le=20)
    """Correspondence threshold before the adaptive threshold has seen any motion, metres (at least
    0.5, as for kiss-icp: 3 × it must exceed the first frames' motion)."""
    min_motion_th: float = Field(KITTI_PRESET["min_motion_th"], ge=0)
    """Motions below this (metres) do not update the adaptive threshold."""
    max_num_iterations: int = Field(KITTI_PRESET["max_num_iterations"], ge=1, le=MAX_ITERATIONS)
    """Most ICP iterations per scan."""
    convergence_criterion: float = Field(KITTI_PRESET["convergence_criterion"], gt=0, le=1)
    """ICP stops when the update is smaller than this."""

    def __post_init__(self) -> None:
        if not self.min_range < self.max_range:
            raise ValueError(f"need min_range < max_range, got min_range={self.min_range}, max_range={self.max_range}")


def genz_config(config: GenZConfig) -> Any:
    """genz-icp's ``GenZConfig`` for ``config``, built and validated by genz-icp's pydantic models."""
    from genz_icp.config import GenZConfig as LibraryConfig

    models = {"data": DataConfig, "mapping": MappingConfig, "registration": RegistrationConfig,
              "adaptive_threshold": AdaptiveThresholdConfig}
    return LibraryConfig(**{section: models[section](**{k: getattr(config, k) for k in names})
                            for section, names in SECTIONS.items()})


def correct_kitti_scan(xyz: np.ndarray) -> np.ndarray:
    """genz-icp's KITTI scan correction of (N, 3) float64 points."""
    from genz_icp.pybind import genz_icp_pybind

    return np.asarray(genz_icp_pybind._correct_kitti_scan(genz_icp_pybind._Vector3dVector(xyz)))


class GenZICPEstimator(Estimator):
    """Stateful: :meth:`step` feeds one genz-icp pipeline; :meth:`reset` drops it and its map."""

    name = "genz-icp"
    description = "the genz-icp pipeline (KISS-ICP with planarity-weighted point-to-plane/point-to-point ICP)"
    Config = GenZConfig
    pairwise = False

    def __init__(self, config: GenZConfig | None = None):
        super().__init__(config)
        self.pipeline: Any = None

    def new_pipeline(self) -> Any:
        """A fresh ``genz_icp.genz_icp.GenZICP`` with this estimator's settings."""
        from genz_icp.genz_icp import GenZICP

        return GenZICP(genz_config(self.config))

    def preprocess(self, points: np.ndarray) -> np.ndarray:
        """(N, 3+) velodyne points → (N, 3) float64, KITTI-corrected when ``correct_scan``."""
        return scan_xyz(points, correct_kitti_scan if self.config.correct_scan else None)

    def reset(self) -> None:
        super().reset()
        self.pipeline = None

    def step(self, frame: Frame) -> Registration | None:
        """Register ``frame`` into the map; ``T_{prev,this} = Q_this⁻¹ · Q_prev``, ``None`` first."""
        t0 = time.perf_counter()
        xyz = self._preprocess_frame(frame)
        c = self.config
        require_points(len(xyz), "points in the scan")
        first = self.pipeline is None
        if first:
            self.pipeline = self.new_pipeline()
        previous = self.pipeline.last_pose.copy()
        non_planar, planar = self.pipeline.register_frame(xyz, azimuth_times(xyz) if c.deskew else None)
        if first:
            return None
        # genz-icp hands back the scan itself when its registration matched no point
        matched = 0 if len(planar) == 0 and non_planar is xyz else len(planar) + len(non_planar)
        require_points(matched, "points genz-icp matched to its map", "raise initial_threshold or voxel_size")
        T = inverse(self.pipeline.last_pose) @ previous
        return Registration(T, seconds=time.perf_counter() - t0,
                            info={"planar_points": len(planar), "non_planar_points": len(non_planar)})
