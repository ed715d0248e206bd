"""``icp``: Open3D's ICP (``open3d.pipelines.registration.registration_icp``) between consecutive scans.

Three inputs, all made from the raw scan:

- ``input=voxel`` (default): the full scan, voxel-downsampled to ``voxel_size`` (Open3D's
  ``voxel_down_sample``, one centroid per voxel);
- ``input=sampled``: the paper's sampled clouds (``kittiodom.sampling.sample_frame``: ±50 m crop,
  Patchwork++ ground split, farthest point sampling; non-ground and ground points concatenated),
  as in the paper's "ICP" column, sampled on the fly;
- ``input=points``: the points as given (no downsampling; ``deep+icp`` refines on its sampled clouds).

Point-to-plane uses normals of the target estimated by Open3D within ``normal_radius``. In a
sequence the initial guess is the previous pair's estimate (``init=constant-velocity``) or the
identity. :meth:`ICPEstimator.register` returns Open3D's ``fitness`` and ``inlier_rmse`` in the
:class:`~kittiodom.estimators.base.Registration`.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np

from kittiodom.config import MAX_ITERATIONS
from kittiodom.errors import InputError
from kittiodom.estimators.base import Estimator, Field, Registration, configuration, require_points
from kittiodom.validate import MAX_SEED

MIN_NORMAL_SPREAD = 1e-3
"""Point-to-plane needs the target's normals at the correspondences to point in three directions:
the smallest eigenvalue of their mean outer product ``Σ n nᵀ / n`` (which sums to 1) must reach
this. Real KITTI scans at the defaults give 0.12–0.26; a ``normal_radius`` below the point spacing
leaves every normal at Open3D's fallback ``(0, 0, 1)`` (0.0), and ICP then slides in x and y
(``normal_radius=0.01``: 1 cm of the 47 cm motion, at fitness 0.92)."""


@configuration
class ICPConfig:
    """Parameters of :class:`ICPEstimator` (metres). Defaults were tuned on the real KITTI pairs."""

    method: Literal["point-to-plane", "point-to-point"] = "point-to-plane"
    """Point-to-plane (normals of the target) or point-to-point error."""
    input: Literal["voxel", "sampled", "points"] = "voxel"
    """``voxel``: voxel-downsampled full scan; ``sampled``: the paper's sampled clouds; ``points``: as given."""
    voxel_size: float = Field(0.3, ge=0.01, le=10)
    """Voxel edge for ``input=voxel``, metres (ignored otherwise; below 1 cm Open3D's voxel grid overflows)."""
    max_correspondence_distance: float = Field(1.0, gt=0, le=100)
    """Pairs farther apart than this (metres) are not matched."""
    max_iterations: int = Field(100, ge=1, le=MAX_ITERATIONS)
    """Most ICP iterations per pair."""
    tolerance: float = Field(1e-6, gt=0, lt=1)
    """Stop when fitness and inlier RMSE change by less than this (relative; Open3D's default)."""
    normal_radius: float = Field(1.0, gt=0, le=100)
    """Search radius (metres, at most 30 neighbours) of the normals for point-to-plane; it must reach
    past the point spacing (about ``voxel_size`` for ``input=voxel``), or the normals are undefined and
    the pair fails (:data:`MIN_NORMAL_SPREAD`)."""
    init: Literal["constant-velocity", "identity"] = "constant-velocity"
    """Initial guess within a sequence: the previous estimate, or no motion."""
    sampling: str = "8k4k"
    """Sampling configuration for ``input=sampled`` (see ``kittiodom.sampling.SamplingConfig.parse``)."""
    seed: int = Field(0, ge=0, le=MAX_SEED)
    """Seed of the farthest-point-sampling start points (``input=sampled``); in a sequence each frame uses
    ``kittiodom.sampling.frame_seed(seed, frame.index)``, as ``kittiodom prepare`` does."""

    def __post_init__(self) -> None:
        if self.input == "sampled":
            from kittiodom.sampling import SamplingConfig

            try:  # an unknown configuration fails here, not at the first frame
                SamplingConfig.parse(self.sampling)
            except InputError as exc:
                raise ValueError(f"sampling={self.sampling!r}: {exc}") from None


class ICPEstimator(Estimator):
    """Pairwise Open3D ICP; ``register`` returns ``T`` mapping source points onto the target."""

    name = "icp"
    description = "Open3D ICP (point-to-plane or point-to-point) on a voxel-downsampled scan or the paper's sampled clouds"
    Config = ICPConfig

    def __init__(self, config: ICPConfig | None = None):
        super().__init__(config)
        self._sampling = None

    def _sampling_config(self):
        if self._sampling is None:
            from kittiodom.sampling import SamplingConfig

            self._sampling = SamplingConfig.parse(self.config.sampling)
        return self._sampling

    def preprocess(self, points: np.ndarray) -> Any:
        """(N, 3+) velodyne points → an ``open3d.geometry.PointCloud`` (with normals for point-to-plane)."""
        import open3d as o3d

        c = self.config
        points = np.asarray(points)
        if c.input == "sampled":
            from kittiodom.sampling import sample_frame

            frame = sample_frame(points, self._sampling_config(), seed=self.sampling_seed(c.seed))
            xyz = np.concatenate([frame.nonground, frame.ground]).astype(np.float64)
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        else:
            xyz = np.ascontiguousarray(points[:, :3], dtype=np.float64)
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
            if c.input == "voxel":
                cloud = cloud.voxel_down_sample(c.voxel_size)
        require_points(len(cloud.points), f"points left after preprocessing (input={c.input})",
                       f"voxel_size={c.voxel_size}" if c.input == "voxel" else "")
        if c.method == "point-to-plane":
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius, max_nn=30))
        return cloud

    def _cloud(self, value: Any) -> Any:
        import open3d as o3d

        return value if isinstance(value, o3d.geometry.PointCloud) else self.preprocess(value)

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> Registration:
        """``T`` (4x4, velodyne frame) with ``x_target ≈ T · x_source``, Open3D's fitness and inlier RMSE.

        ``source``/``target`` are outputs of :meth:`preprocess` or raw (N, 3+) point arrays.
        """
        from open3d.pipelines import registration as reg

        t0 = time.perf_counter()
        c = self.config
        src, tgt = self._cloud(source), self._cloud(target)
        if c.method == "point-to-plane":
            estimation = reg.TransformationEstimationPointToPlane()
        else:
            estimation = reg.TransformationEstimationPointToPoint()
        criteria = reg.ICPConvergenceCriteria(
            relative_fitness=float(c.tolerance), relative_rmse=float(c.tolerance), max_iteration=int(c.max_iterations)
        )
        guess = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
        result = reg.registration_icp(src, tgt, float(c.max_correspondence_distance), guess, estimation, criteria)
        require_points(len(result.correspondence_set), f"ICP correspondences within {c.max_correspondence_distance} m",
                       "raise max_correspondence_distance or give --init")
        if c.method == "point-to-plane":
            check_normals(tgt, result.correspondence_set, c.normal_radius)
        return Registration(
            np.asarray(result.transformation), fitness=result.fitness, inlier_rmse=result.inlier_rmse,
            seconds=time.perf_counter() - t0, info={"correspondences": len(result.correspondence_set)},
        )

    def initial_guess(self) -> np.ndarray | None:
        """The previous pair's estimate (``init=constant-velocity``) or none."""
        last = self.last_registration
        if self.config.init == "constant-velocity" and last is not None:
            return last.transformation
        return None


def normal_spread(target: Any, correspondences: Any) -> float:
    """The smallest eigenvalue of ``Σ n nᵀ / n`` over the target normals ``n`` of the correspondences
    (0: all parallel, 1/3: evenly in every direction)."""
    normals = np.asarray(target.normals)[np.asarray(correspondences)[:, 1]]
    return float(np.linalg.eigvalsh(normals.T @ normals / len(normals))[0])


def check_normals(target: Any, correspondences: Any, radius: float) -> None:
    """``ValueError`` (a failed pair) when point-to-plane ICP rested on degenerate normals (:data:`MIN_NORMAL_SPREAD`)."""
    spread = normal_spread(target, correspondences)
    if spread < MIN_NORMAL_SPREAD:
        raise ValueError(f"point-to-plane ICP is degenerate: the target's normals point in fewer than three directions "
                         f"(spread {spread:.1e} < {MIN_NORMAL_SPREAD:g}); normal_radius={radius:g} m finds too few "
                         "neighbours: raise it above the point spacing (default 1.0)")
