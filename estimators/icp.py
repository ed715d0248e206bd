"""``icp``: Open3D's ICP (``open3d.pipelines.registration.registration_icp``) between consecutive scans.

Two inputs:

- ``input=voxel`` (default): the full scan, voxel-downsampled to ``voxel_size`` (Open3D's
  ``voxel_down_sample``, one centroid per voxel);
- ``input=sampled``: the paper's sampled clouds (``kittiodom.sampling.sample_frame``: ±50 m crop,
  Patchwork++ ground split, farthest point sampling; non-ground and ground points concatenated),
  as in the paper's "ICP" column, sampled on the fly from the raw scan (so ``input_kind`` is ``raw``).

Point-to-plane uses normals of the target estimated by Open3D within ``normal_radius``. In a
sequence the initial guess is the previous pair's estimate (``init=constant-velocity``) or the
identity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from kittiodom.estimators.base import Estimator

from kittiodom.errors import InputError


@dataclass
class ICPConfig:
    """Parameters of :class:`ICPEstimator` (metres). Defaults were tuned on the real KITTI pairs."""

    method: Literal["point-to-plane", "point-to-point"] = "point-to-plane"
    input: Literal["voxel", "sampled"] = "voxel"
    """``voxel``: voxel-downsampled full scan; ``sampled``: the paper's sampled clouds."""
    voxel_size: float = 0.3
    """Voxel edge for ``input=voxel``, metres (ignored for ``sampled``)."""
    max_correspondence_distance: float = 1.0
    """Pairs farther apart than this (metres) are not matched."""
    max_iterations: int = 100
    tolerance: float = 1e-6
    """Stop when fitness and inlier RMSE change by less than this (relative; Open3D's default)."""
    normal_radius: float = 1.0
    """Search radius (metres, at most 30 neighbours) of the normals for point-to-plane."""
    init: Literal["constant-velocity", "identity"] = "constant-velocity"
    """Initial guess within a sequence: the previous estimate, or no motion."""
    sampling: str = "8k4k"
    """Sampling configuration for ``input=sampled`` (see ``kittiodom.sampling.SamplingConfig.parse``)."""
    seed: int = 0
    """Seed of the farthest-point-sampling start points (``input=sampled``); in a sequence each frame uses
    ``kittiodom.sampling.frame_seed(seed, frame.index)``, as ``kittiodom prepare`` does."""

    def __post_init__(self) -> None:
        for key in ("max_correspondence_distance", "normal_radius", "tolerance"):
            if not getattr(self, key) > 0:
                raise InputError(f"icp: {key} must be positive, got {getattr(self, key)}")
        if self.voxel_size < 0 or self.max_iterations < 1:
            raise InputError("icp: voxel_size must be >= 0 and max_iterations >= 1")
        if self.input == "sampled":
            from kittiodom.sampling import SamplingConfig

            SamplingConfig.parse(self.sampling)  # an unknown configuration fails here, not at the first frame


class ICPEstimator(Estimator):
    """Pairwise Open3D ICP; ``register`` returns ``T`` mapping source points onto the target."""

    name = "icp"
    description = "Open3D ICP (point-to-plane or point-to-point) on a voxel-downsampled scan or the paper's sampled clouds"
    Config = ICPConfig
    input_kind = "raw"

    def __init__(self, config: ICPConfig | None = None):
        super().__init__(config)
        self.last_info: dict[str, Any] = {}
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
            if c.voxel_size > 0:
                cloud = cloud.voxel_down_sample(c.voxel_size)
        if len(cloud.points) == 0:
            raise ValueError("no point left after preprocessing")
        if c.method == "point-to-plane":
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=c.normal_radius, max_nn=30))
        return cloud

    def _cloud(self, value: Any) -> Any:
        import open3d as o3d

        return value if isinstance(value, o3d.geometry.PointCloud) else self.preprocess(value)

    def register(self, source: Any, target: Any, init: np.ndarray | None = None) -> np.ndarray:
        """``T`` (4x4, velodyne frame) with ``x_target ≈ T · x_source``.

        ``source``/``target`` are outputs of :meth:`preprocess` or raw (N, 3+) point arrays.
        """
        from open3d.pipelines import registration as reg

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
        self.last_info = {"fitness": float(result.fitness), "inlier_rmse": float(result.inlier_rmse)}
        if result.fitness == 0.0:
            raise ValueError(
                f"ICP found no correspondence within {c.max_correspondence_distance} m "
                "(raise max_correspondence_distance or give --init)"
            )
        return np.array(result.transformation, dtype=np.float64)


    def initial_guess(self) -> np.ndarray | None:
        return self._last_T if self.config.init == "constant-velocity" else None
