"""``kiss-icp``: the ``kiss-icp`` package's odometry pipeline (``kiss_icp.kiss_icp.KissICP``).

KISS-ICP keeps a local voxel map, an adaptive correspondence threshold and a constant-velocity
prediction; this wrapper only feeds it scans and turns its poses into labels. It returns LiDAR
poses ``Q_i`` (the first registered frame at the identity), hence
``T_{i,i+1} = Q_{i+1}⁻¹ · Q_i`` (``docs/conventions.md``). Inside a sequence
:meth:`~KissICPEstimator.step` feeds one pipeline, so each estimate depends on the map built from
the scans before; two independent scans (``kittiodom register``) are registered by a fresh
pipeline holding only the source scan.

The configuration is kiss-icp's own: the defaults are read from its pydantic models
(``kiss_icp.config.config``) and :func:`kiss_config` builds its ``KISSConfig`` from them, which
validates the values again; kittiodom adds the ranges and its two KITTI options.

KITTI specifics, as in kiss-icp's own KITTI loader: ``correct_scan`` applies kiss-icp's KITTI
scan correction (``_correct_kitti_scan``: the HDL-64E vertical-angle fix of 0.22°) to each scan.
kiss-icp's loader hands KITTI scans over without per-point times, so it does not deskew them
(KITTI's odometry scans are already motion-compensated); ``deskew=true`` enables kiss-icp's
motion compensation with per-point times taken from the azimuth of each point, for a sensor
spinning clockwise seen from above and starting behind it: ``t = (π − atan2(y, x)) / 2π``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig

from kittiodom.config import MAX_ITERATIONS, MAX_THREADS
from kittiodom.estimators.base import MIN_POINTS, Estimator, Field, Frame, Registration, configuration, require_points
from kittiodom.transforms import inverse

_DATA, _MAPPING, _REGISTRATION, _THRESHOLD = DataConfig(), MappingConfig(), RegistrationConfig(), AdaptiveThresholdConfig()

MIN_VOXEL_SIZE = 0.25
"""Smallest map voxel (metres) of the kiss-icp family: measured on real KITTI scans, 0.2 m still
tracks a 0.7 m frame motion (within 3 cm of the default), 0.1 m does not."""
MIN_INITIAL_THRESHOLD = 0.5
"""Smallest initial threshold (metres): 3 × 0.5 m covers a first motion of 1.5 m a frame (54 km/h at
10 Hz); measured on real KITTI scans, 0.2 m still tracks 0.7 m a frame, 0.1 m does not."""

SECTIONS: dict[str, tuple[str, ...]] = {
    "data": ("max_range", "min_range", "deskew"),
    "mapping": ("voxel_size", "max_points_per_voxel"),
    "registration": ("max_num_iterations", "convergence_criterion", "max_num_threads"),
    "adaptive_threshold": ("initial_threshold", "min_motion_th"),
}
"""Where each parameter lives in ``kiss_icp.config.KISSConfig``."""


@configuration
class KissConfig:
    """kiss-icp settings (defaults: kiss-icp's own, except ``deskew``, off as in its KITTI loader), metres."""

    max_range: float = Field(_DATA.max_range, gt=0, le=1000)
    """Points farther than this from the sensor are dropped, metres."""
    min_range: float = Field(_DATA.min_range, ge=0)
    """Points nearer than this are dropped, metres (below ``max_range``)."""
    deskew: bool = False
    """Motion-compensate each scan with kiss-icp, per-point times from the azimuth (see module doc)."""
    correct_scan: bool = True
    """Apply kiss-icp's KITTI scan correction (vertical angle) to every scan, as kiss-icp does on KITTI."""
    voxel_size: float | None = Field(_MAPPING.voxel_size, ge=MIN_VOXEL_SIZE, le=10)
    """Map voxel size, metres; none: kiss-icp's rule ``max_range / 100``. Correspondences are searched
    in the neighbouring voxels only: below 0.25 m they reach too short for a frame's motion (0.1 m
    left 5 real KITTI frames at 5 cm of their 0.7 m motion)."""
    max_points_per_voxel: int = Field(_MAPPING.max_points_per_voxel, ge=1, le=1000)
    """Points kept per map voxel."""
    initial_threshold: float = Field(_THRESHOLD.initial_threshold, ge=MIN_INITIAL_THRESHOLD, le=20)
    """Correspondence threshold before the adaptive threshold has seen any motion, metres: ICP matches
    within 3 × this, which must exceed the first frames' motion (the prediction starts at rest), or the
    estimate stays near rest and the threshold never adapts (0.1 m: 2 cm steps on 0.7 m of motion)."""
    min_motion_th: float = Field(_THRESHOLD.min_motion_th, ge=0)
    """Motions below this (metres) do not update the adaptive threshold."""
    max_num_iterations: int = Field(_REGISTRATION.max_num_iterations, ge=1, le=MAX_ITERATIONS)
    """Most ICP iterations per scan."""
    convergence_criterion: float = Field(_REGISTRATION.convergence_criterion, gt=0, le=1)
    """ICP stops when the update is smaller than this."""
    max_num_threads: int = Field(_REGISTRATION.max_num_threads, ge=0, le=MAX_THREADS)
    """0: kiss-icp picks the number of threads."""

    def __post_init__(self) -> None:
        if not self.min_range < self.max_range:
            raise ValueError(f"need min_range < max_range, got min_range={self.min_range}, max_range={self.max_range}")


def kiss_config(config: KissConfig) -> Any:
    """kiss-icp's ``KISSConfig`` for ``config``, built and validated by kiss-icp's pydantic models.

    The one rule repeated here is kiss-icp's default voxel size ``max_range / 100``, which kiss-icp
    applies only in its YAML-file loader (``kiss_icp.config.load_config``).
    """
    from kiss_icp.config import KISSConfig

    values = {name: getattr(config, name) for names in SECTIONS.values() for name in names}
    if values["voxel_size"] is None:
        values["voxel_size"] = float(config.max_range / 100.0)
    models = {"data": DataConfig, "mapping": MappingConfig, "registration": RegistrationConfig,
              "adaptive_threshold": AdaptiveThresholdConfig}
    return KISSConfig(**{section: models[section](**{k: values[k] for k in names}) for section, names in SECTIONS.items()})


def scan_xyz(points: np.ndarray, correct: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """(N, 3+) velodyne points → (N, 3) contiguous float64, passed through ``correct`` (a KITTI scan
    correction) when given: what the kiss-icp family of pipelines takes."""
    xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    return correct(xyz) if correct is not None else xyz


def correct_kitti_scan(xyz: np.ndarray) -> np.ndarray:
    """kiss-icp's KITTI scan correction of (N, 3) float64 points."""
    from kiss_icp.pybind import kiss_icp_pybind

    return np.asarray(kiss_icp_pybind._correct_kitti_scan(kiss_icp_pybind._Vector3dVector(xyz)))


def overlap(points: np.ndarray, pose: np.ndarray, others: np.ndarray, other_pose: np.ndarray, radius: float) -> int:
    """How many of ``points`` (sensor frame, at ``pose``) lie within ``radius`` metres of one of ``others``
    (at ``other_pose``): the correspondences a scan-to-scan match would find."""
    from scipy.spatial import cKDTree

    def world(p: np.ndarray, T: np.ndarray) -> np.ndarray:
        return np.asarray(p)[:, :3] @ T[:3, :3].T + T[:3, 3]

    distances, _ = cKDTree(world(others, other_pose)).query(world(points, pose), distance_upper_bound=radius)
    return int(np.isfinite(distances).sum())


def no_match(name: str, threshold: float, config: Any) -> None:
    """Raise the ``ValueError`` of a kiss-icp-like pipeline whose ICP found no correspondence."""
    voxel = config.voxel_size if config.voxel_size is not None else config.max_range / 100.0
    raise ValueError(f"{name} found no correspondence between the scan and its map (threshold {3 * threshold:.3g} m, "
                     f"voxel_size={voxel:g} m): the pose is its motion model's guess, not a fit; raise "
                     "initial_threshold or voxel_size")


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


def azimuth_times(xyz: np.ndarray) -> np.ndarray:
    """Per-point times in [0, 1] of one sweep from the azimuth (clockwise spin starting behind)."""
    return (np.pi - np.arctan2(xyz[:, 1], xyz[:, 0])) / (2.0 * np.pi)


class KissICPEstimator(Estimator):
    """Stateful: :meth:`step` feeds the kiss-icp pipeline; :meth:`register` runs a fresh one on two scans."""

    name = "kiss-icp"
    description = "the kiss-icp pipeline (adaptive threshold, local voxel map, constant-velocity prediction)"
    Config = KissConfig

    def __init__(self, config: KissConfig | None = None):
        super().__init__(config)
        self._kiss_config = None
        self.pipeline: Any = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        """The last registered scan's points and pose (:meth:`_matched`)."""

    def new_pipeline(self) -> Any:
        """A fresh ``kiss_icp.kiss_icp.KissICP`` with this estimator's settings."""
        from kiss_icp.kiss_icp import KissICP

        if self._kiss_config is None:
            self._kiss_config = kiss_config(self.config)
        return KissICP(config=self._kiss_config)

    def preprocess(self, points: np.ndarray) -> np.ndarray:
        """(N, 3+) velodyne points → (N, 3) float64, KITTI-corrected when ``correct_scan``."""
        return scan_xyz(points, correct_kitti_scan if self.config.correct_scan else None)

    def _times(self, xyz: np.ndarray) -> np.ndarray:
        return azimuth_times(xyz) if self.config.deskew else np.zeros(0)

    def reset(self) -> None:
        super().reset()
        self.pipeline = None
        self._last = None

    def _enough(self, count: int) -> None:
        c = self.config
        require_points(count, "points left after kiss-icp's range and voxel filters",
                       f"min_range={c.min_range}, max_range={c.max_range}, voxel_size={c.voxel_size}")

    def _matched(self, pipeline: Any, prediction: np.ndarray, sigma: float, source: np.ndarray) -> None:
        """``ValueError`` (a failed frame) when ICP left the prediction exactly as it was and no point of
        the scan lies within ``3 · sigma`` of the previous scan's: the "estimate" is the motion model's
        guess. (An exact fit, a scan identical to the last, also leaves the prediction as it was.)"""
        previous, self._last = self._last, (source, pipeline.last_pose.copy())
        if np.array_equal(pipeline.last_pose, prediction) and overlap(source, pipeline.last_pose, *previous,
                                                                      3 * sigma) < MIN_POINTS:
            no_match(self.name, sigma, self.config)

    def step(self, frame: Frame) -> Registration | None:
        """Register ``frame`` into the map; ``T_{prev,this} = Q_this⁻¹ · Q_prev``, ``None`` first."""
        t0 = time.perf_counter()
        xyz = self._preprocess_frame(frame)
        first = self.pipeline is None
        if first:
            self.pipeline = self.new_pipeline()
        previous = self.pipeline.last_pose.copy()
        prediction, sigma = previous @ self.pipeline.last_delta, self.pipeline.adaptive_threshold.get_threshold()
        _, source = self.pipeline.register_frame(xyz, self._times(xyz))
        self._enough(len(source))
        if first:
            self._last = (source, self.pipeline.last_pose.copy())
            return None
        self._matched(self.pipeline, prediction, sigma, source)
        T = inverse(self.pipeline.last_pose) @ previous
        return Registration(T, seconds=time.perf_counter() - t0, info={"registered_points": len(source)})

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> Registration:
        """``T`` mapping ``source`` onto ``target`` with a fresh pipeline (source first, at the identity).

        ``source`` and ``target`` are outputs of :meth:`preprocess`; ``init`` (a guess of ``T``)
        becomes kiss-icp's motion prediction for the second scan.
        """
        t0 = time.perf_counter()
        source = np.ascontiguousarray(np.asarray(source)[:, :3], dtype=np.float64)
        target = np.ascontiguousarray(np.asarray(target)[:, :3], dtype=np.float64)
        pipeline = self.new_pipeline()
        _, kept = pipeline.register_frame(source, self._times(source))
        self._enough(len(kept))
        self._last = (kept, pipeline.last_pose.copy())
        if init is not None:
            # Sophus (inside kiss-icp) aborts the process on a rotation that is not orthonormal to
            # machine precision, as KITTI's 7-digit poses are not: project onto SO(3) first
            pipeline.last_delta = inverse(orthonormalized(np.asarray(init, dtype=np.float64)))
        prediction, sigma = pipeline.last_pose @ pipeline.last_delta, pipeline.adaptive_threshold.get_threshold()
        _, registered = pipeline.register_frame(target, self._times(target))
        self._enough(len(registered))
        self._matched(pipeline, prediction, sigma, registered)
        return Registration(inverse(pipeline.last_pose), seconds=time.perf_counter() - t0,
                            info={"registered_points": len(registered)})
