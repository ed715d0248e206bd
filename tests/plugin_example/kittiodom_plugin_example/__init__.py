"""Example kittiodom estimator plugin: the translation between scan centroids."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from kittiodom.estimators.base import Estimator


@dataclass
class CentroidConfig:
    radius: float = 20.0
    """Only points within this distance of the sensor (metres) enter the centroid."""


class CentroidEstimator(Estimator):
    """``T`` = translation from the source centroid to the target centroid (no rotation)."""

    name = "example-centroid"
    description = "example plugin: translation between the scans' centroids within a radius (no rotation)"
    Config = CentroidConfig
    input_kind = "raw"

    def preprocess(self, points: np.ndarray) -> np.ndarray:
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        near = xyz[np.linalg.norm(xyz, axis=1) <= self.config.radius]
        if len(near) == 0:
            raise ValueError(f"no point within {self.config.radius} m")
        return near.mean(axis=0)

    def register(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = np.asarray(target) - np.asarray(source)
        return T
