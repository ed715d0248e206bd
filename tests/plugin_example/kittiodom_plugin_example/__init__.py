"""Example kittiodom estimator plugin: the translation between scan centroids."""

from __future__ import annotations

import numpy as np

from kittiodom.estimators.base import Estimator, Field, Registration, configuration


@configuration
class CentroidConfig:
    radius: float = Field(20.0, gt=0)
    """Only points within this distance of the sensor (metres) enter the centroid."""


class CentroidEstimator(Estimator):
    """``T`` = translation from the source centroid to the target centroid (no rotation)."""

    name = "example-centroid"
    description = "example plugin: translation between the scans' centroids within a radius (no rotation)"
    Config = CentroidConfig
    pairwise = True  # registers two independent scans (the default, stated for the example)

    def preprocess(self, points: np.ndarray) -> np.ndarray:
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        near = xyz[np.linalg.norm(xyz, axis=1) <= self.config.radius]
        if len(near) == 0:
            raise ValueError(f"no point within {self.config.radius} m")
        return near.mean(axis=0)

    def register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> Registration:
        T = np.eye(4)
        T[:3, 3] = np.asarray(target) - np.asarray(source)
        return Registration(T, info={"centroid_distance_m": float(np.linalg.norm(T[:3, 3]))})
