"""Baselines that read no geometry: ``identity`` and ``constant-velocity``.

They are the floors of every results table: an estimator that does not beat them has learned
nothing from the scans. Both still walk the sequence's scan frames (so their trajectories cover
the same frames as every other scan estimator) but ignore the points.
"""

from __future__ import annotations

import numpy as np

from kittiodom.estimators.base import Estimator, Field, Registration, configuration
from kittiodom.transforms import from_rt, inverse

KITTI_MEAN_FORWARD_M_PER_FRAME = 0.958
"""Mean forward ego-motion per frame (+x, velodyne frame, metres) of the ground truth of KITTI
sequences 00–08: 0.9576 m over their 20,400 frame pairs (lateral 0.0001 m, vertical 0.011 m,
mean yaw −0.001°), i.e. about 34.5 km/h at 10 Hz."""


class IdentityEstimator(Estimator):
    """Predicts no motion: ``T = I`` for every pair."""

    name = "identity"
    description = "floor: no motion between frames (T = I); reads no geometry"

    def preprocess(self, points: np.ndarray) -> None:
        return None  # reads no geometry

    def register(self, source: object, target: object, init: np.ndarray | None = None) -> Registration:
        return Registration(np.eye(4))


@configuration
class ConstantVelocityConfig:
    """A fixed ego-motion per frame in the velodyne frame (x forward, y left, z up)."""

    speed: float = KITTI_MEAN_FORWARD_M_PER_FRAME
    """Forward motion per frame along +x, metres (default: the KITTI 00–08 ground-truth mean)."""
    lateral: float = 0.0
    """Motion per frame along +y (left), metres."""
    vertical: float = 0.0
    """Motion per frame along +z (up), metres."""
    yaw_rate: float = Field(0.0, ge=-180.0, le=180.0)
    """Rotation per frame about +z, degrees (positive: turning left)."""


class ConstantVelocityEstimator(Estimator):
    """Predicts the same ego-motion for every pair, from its parameters (not from the scans).

    The ego-motion ``M`` (pose of frame i+1 seen from frame i) is a rotation of ``yaw_rate``
    about z and the translation ``(speed, lateral, vertical)``; the returned label is
    ``T_{i,i+1} = M⁻¹``. With the defaults it drives straight ahead at KITTI's mean speed.
    """

    name = "constant-velocity"
    description = "floor: the same ego-motion every frame (default: straight ahead at KITTI's mean 0.958 m/frame)"
    Config = ConstantVelocityConfig

    def motion(self) -> np.ndarray:
        """The ego-motion ``M`` per frame (4x4, velodyne frame)."""
        c = self.config
        a = np.radians(c.yaw_rate)
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        return from_rt(R, [c.speed, c.lateral, c.vertical])

    def preprocess(self, points: np.ndarray) -> None:
        return None  # reads no geometry

    def register(self, source: object, target: object, init: np.ndarray | None = None) -> Registration:
        return Registration(inverse(self.motion()))
