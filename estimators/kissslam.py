"""``kiss-slam``: the ``kiss-slam`` package's SLAM pipeline (``kiss_slam.slam.KissSLAM``): KISS-ICP with loop closure.

KISS-SLAM runs kiss-icp's odometry inside local maps of ``splitting_distance`` metres; when a local
map is finished, MapClosures (ground-aligned density images, ORB features) looks for a loop
closure against the earlier ones, validates it with Open3D ICP and an overlap test, and optimizes
the graph of local maps. At the end of a sequence its own pipeline (``kiss_slam.pipeline.SlamPipeline``)
closes the last local map and runs a fine-grained pose-graph optimization over every frame
(``KissSLAM.fine_grained_optimization``): those are the poses it reports.

How that enters kittiodom's trajectory: :meth:`KissSLAMEstimator.step` returns kiss-slam's odometry
of each frame (``T_{prev,this}`` = the inverse of its odometry's ``last_delta``), as any sequence
pipeline does; :meth:`KissSLAMEstimator.finish`, called once after the last frame, runs that same
end of sequence and returns the optimized LiDAR poses of every frame stepped since the last reset,
which **replace** the integrated odometry (loop closures move frames already passed). Before the
first closure, and on a drive that never revisits a place, the two agree up to the optimizer's
tolerance. ``info["closures"]`` counts the closures accepted so far.

The defaults are kiss-slam's own (``kiss_slam.config.KissSLAMConfig``, with kiss-icp's odometry
defaults), except, as for ``kiss-icp`` on KITTI (kiss-icp's KITTI loader, which kiss-slam uses):
``correct_scan`` applies kiss-icp's KITTI scan correction and scans are not deskewed. kiss-slam's
progress lines ("KissSLAM| Closure Detected" ...) are kept off the terminal.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from kiss_slam.config import KissSLAMConfig

from kittiodom.config import MAX_ITERATIONS, MAX_THREADS
from kittiodom.estimators.base import MIN_POINTS, Estimator, Field, Frame, Registration, configuration, require_points
from kittiodom.estimators.kiss import (
    MIN_INITIAL_THRESHOLD,
    MIN_VOXEL_SIZE,
    azimuth_times,
    correct_kitti_scan,
    no_match,
    overlap,
    scan_xyz,
)
from kittiodom.transforms import inverse

_D = KissSLAMConfig()
_ODOM = _D.odometry

SECTIONS: dict[str, tuple[tuple[str, str], ...]] = {
    "odometry.preprocessing": (("max_range", "max_range"), ("min_range", "min_range"), ("deskew", "deskew")),
    "odometry.mapping": (("voxel_size", "voxel_size"), ("max_points_per_voxel", "max_points_per_voxel")),
    "odometry.registration": (("max_num_iterations", "max_num_iterations"),
                              ("convergence_criterion", "convergence_criterion"), ("max_num_threads", "max_num_threads")),
    "odometry.adaptive_threshold": (("initial_threshold", "initial_threshold"), ("min_motion_th", "min_motion_th")),
    "local_mapper": (("local_map_voxel_size", "voxel_size"), ("splitting_distance", "splitting_distance")),
    "loop_closer": (("overlap_threshold", "overlap_threshold"),),
    "loop_closer.detector": (("density_map_resolution", "density_map_resolution"),
                             ("density_threshold", "density_threshold"),
                             ("hamming_distance_threshold", "hamming_distance_threshold"),
                             ("inliers_threshold", "inliers_threshold")),
    "pose_graph_optimizer": (("pgo_max_iterations", "max_iterations"),),
}
"""``{section of KissSLAMConfig: ((kittiodom parameter, kiss-slam field), ...)}``."""


@configuration
class KissSLAMSettings:
    """kiss-slam settings (defaults: kiss-slam's own; KITTI scan handling as kiss-icp's KITTI loader), metres."""

    max_range: float = Field(_ODOM.preprocessing.max_range, gt=0, le=1000)
    """Points farther than this from the sensor are dropped, metres."""
    min_range: float = Field(_ODOM.preprocessing.min_range, ge=0)
    """Points nearer than this are dropped, metres (below ``max_range``)."""
    deskew: bool = False
    """Motion-compensate each scan, per-point times from the azimuth (off, as kiss-icp's KITTI loader)."""
    correct_scan: bool = True
    """Apply kiss-icp's KITTI scan correction (vertical angle) to every scan, as its KITTI loader does."""
    voxel_size: float | None = Field(_ODOM.mapping.voxel_size, ge=MIN_VOXEL_SIZE, le=10)
    """Odometry map voxel, metres; none: kiss-slam's rule ``max_range / 100``."""
    max_points_per_voxel: int = Field(_ODOM.mapping.max_points_per_voxel, ge=1, le=1000)
    """Points kept per odometry map voxel."""
    initial_threshold: float = Field(_ODOM.adaptive_threshold.initial_threshold, ge=MIN_INITIAL_THRESHOLD, le=20)
    """Correspondence threshold before the adaptive threshold has seen any motion, metres."""
    min_motion_th: float = Field(_ODOM.adaptive_threshold.min_motion_th, ge=0)
    """Motions below this (metres) do not update the adaptive threshold."""
    max_num_iterations: int = Field(_ODOM.registration.max_num_iterations, ge=1, le=MAX_ITERATIONS)
    """Most ICP iterations per scan."""
    convergence_criterion: float = Field(_ODOM.registration.convergence_criterion, gt=0, le=1)
    """ICP stops when the update is smaller than this."""
    max_num_threads: int = Field(_ODOM.registration.max_num_threads, ge=0, le=MAX_THREADS)
    """0: kiss-icp picks the number of threads (poses agree to about 1e-14 between runs); 1: bit-identical."""
    local_map_voxel_size: float = Field(_D.local_mapper.voxel_size, gt=0, le=100)
    """Voxel of the local maps that loop closures match, metres."""
    splitting_distance: float = Field(_D.local_mapper.splitting_distance, gt=0)
    """A new local map starts after this many metres of travel."""
    overlap_threshold: float = Field(_D.loop_closer.overlap_threshold, gt=0, le=1)
    """Share of voxels two local maps must share for a closure to be accepted."""
    density_map_resolution: float = Field(_D.loop_closer.detector.density_map_resolution, gt=0)
    """MapClosures' density-image pixel, metres."""
    density_threshold: float = Field(_D.loop_closer.detector.density_threshold, ge=0, le=1)
    """MapClosures: density-image pixels below this are empty."""
    hamming_distance_threshold: int = Field(_D.loop_closer.detector.hamming_distance_threshold, ge=0, le=256)
    """MapClosures: most Hamming distance of matched ORB descriptors."""
    inliers_threshold: int = Field(_D.loop_closer.detector.inliers_threshold, ge=1, le=100_000)
    """MapClosures: fewest RANSAC inliers of a closure candidate."""
    pgo_max_iterations: int = Field(_D.pose_graph_optimizer.max_iterations, ge=1, le=MAX_ITERATIONS)
    """Most iterations of each pose-graph optimization."""

    def __post_init__(self) -> None:
        if not self.min_range < self.max_range:
            raise ValueError(f"need min_range < max_range, got min_range={self.min_range}, max_range={self.max_range}")


def kiss_slam_config(config: KissSLAMSettings) -> Any:
    """kiss-slam's ``KissSLAMConfig`` for ``config``, validated by its pydantic models.

    Repeats the one rule of kiss-slam's YAML loader (``kiss_slam.config.load_config``): a voxel
    size of none is ``max_range / 100``.
    """
    data = KissSLAMConfig().model_dump()
    for section, pairs in SECTIONS.items():
        node = data
        for part in section.split("."):
            node = node[part]
        for ours, theirs in pairs:
            node[theirs] = getattr(config, ours)
    if data["odometry"]["mapping"]["voxel_size"] is None:
        data["odometry"]["mapping"]["voxel_size"] = float(config.max_range / 100.0)
    data["occupancy_mapper"]["max_range"] = config.max_range
    return KissSLAMConfig(**data)


_QUIET: dict[str, Any] = {}


def _flush_c_stdio() -> None:
    if "libc" not in _QUIET:
        import ctypes

        try:
            _QUIET["libc"] = ctypes.CDLL(None)
        except OSError:  # no C library to flush (not on Linux/macOS)
            _QUIET["libc"] = None
    if _QUIET["libc"] is not None:
        _QUIET["libc"].fflush(None)


@contextlib.contextmanager
def silenced() -> Iterator[None]:
    """Keep kiss-slam's prints and its C++ pose-graph optimizer's log (g2o, on stderr) off the terminal."""
    if "devnull" not in _QUIET:
        _QUIET["devnull"] = os.open(os.devnull, os.O_WRONLY)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            os.dup2(_QUIET["devnull"], 1)
            os.dup2(_QUIET["devnull"], 2)
            try:
                yield
            finally:
                _flush_c_stdio()  # what the C++ side buffered goes to /dev/null too, not later to the terminal
                os.dup2(saved[0], 1)
                os.dup2(saved[1], 2)
    finally:
        for fd in saved:
            os.close(fd)


class KissSLAMEstimator(Estimator):
    """Stateful: :meth:`step` feeds one ``KissSLAM``; :meth:`finish` returns its optimized poses."""

    name = "kiss-slam"
    description = "the kiss-slam pipeline (kiss-icp odometry, MapClosures loop closure, pose-graph optimization)"
    Config = KissSLAMSettings
    pairwise = False

    def __init__(self, config: KissSLAMSettings | None = None):
        super().__init__(config)
        self.slam: Any = None
        self.frames_stepped = 0
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        """The last scan's points and its odometry pose (the check of :meth:`step`)."""

    def new_pipeline(self) -> Any:
        """A fresh ``kiss_slam.slam.KissSLAM`` with this estimator's settings."""
        from kiss_slam.slam import KissSLAM

        return KissSLAM(kiss_slam_config(self.config))

    def preprocess(self, points: np.ndarray) -> np.ndarray:
        """(N, 3+) velodyne points → (N, 3) float64, KITTI-corrected when ``correct_scan``."""
        return scan_xyz(points, correct_kitti_scan if self.config.correct_scan else None)

    def reset(self) -> None:
        super().reset()
        self.slam = None
        self.frames_stepped = 0
        self._last = None

    def step(self, frame: Frame) -> Registration | None:
        """Feed ``frame`` to kiss-slam; its odometry ``T_{prev,this}``, ``None`` for the first frame."""
        t0 = time.perf_counter()
        xyz = self._preprocess_frame(frame)
        c = self.config
        require_points(len(xyz), "points in the scan")
        first = self.slam is None
        if first:
            self.slam = self.new_pipeline()
        odometry = self.slam.odometry
        prediction, sigma = odometry.last_pose @ odometry.last_delta, odometry.adaptive_threshold.get_threshold()
        with silenced():
            self.slam.process_scan(xyz, azimuth_times(xyz) if c.deskew else np.zeros(0))
        self.frames_stepped += 1
        if first:
            self._last = (xyz, odometry.last_pose.copy())
            return None
        registered, self._last = self._last, (xyz, odometry.last_pose.copy())
        if np.array_equal(odometry.last_pose, prediction) and overlap(xyz, odometry.last_pose, *registered,
                                                                      3 * sigma) < MIN_POINTS:
            no_match(self.name, sigma, c)  # its ICP matched no point: the pose is the motion model's guess
        T = inverse(self.slam.odometry.last_delta)
        return Registration(T, seconds=time.perf_counter() - t0, info={"closures": len(self.slam.closures)})

    def finish(self) -> np.ndarray | None:
        """The optimized LiDAR poses ``Q_i`` (n, 4, 4) of the frames stepped since :meth:`reset` (``Q_0 = I``).

        Runs kiss-slam's end of sequence once (close the last local map, fine-grained pose-graph
        optimization, as ``SlamPipeline`` does) and drops the pipeline; ``None`` when no frame was
        stepped. The poses replace the integrated odometry of :meth:`step`.
        """
        if self.slam is None:
            return None
        slam, n = self.slam, self.frames_stepped
        self.reset()
        with silenced():
            slam.generate_new_node()
            slam.local_map_graph.erase_last_local_map()
            poses, _ = slam.fine_grained_optimization()
        Q = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(Q) != n:
            raise RuntimeError(f"kiss-slam returned {len(Q)} optimized poses for {n} frames")
        return inverse(Q[0]) @ Q
