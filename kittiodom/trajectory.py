"""Trajectories: a sequence of poses with the frame index each belongs to."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """Poses (N, 4, 4) float64 and their frame indices (N,) int64, strictly increasing.

    In KITTI files a pose maps the frame's coordinates into those of frame 0 (the world).
    Whether those are camera-0 or velodyne coordinates is the caller's convention; metrics work
    on camera-0 poses.
    """

    poses: np.ndarray
    frames: np.ndarray

    def __post_init__(self) -> None:
        poses = np.asarray(self.poses, dtype=np.float64)
        frames = np.asarray(self.frames, dtype=np.int64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
        if frames.shape != (len(poses),):
            raise ValueError("frames must have one index per pose")
        if len(frames) > 1 and np.any(np.diff(frames) <= 0):
            raise ValueError("frame indices must be strictly increasing")
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "frames", frames)

    @classmethod
    def dense(cls, poses: np.ndarray) -> Trajectory:
        """A trajectory whose poses belong to frames 0..N-1."""
        return cls(poses, np.arange(len(poses)))

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) translations in metres."""
        return self.poses[:, :3, 3]

    @property
    def is_dense(self) -> bool:
        """True when the frames are exactly 0..N-1."""
        return bool(len(self.frames) == 0 or (self.frames[0] == 0 and self.frames[-1] == len(self) - 1))

    def path_length(self) -> float:
        """Length in metres of the polyline through the positions."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def select(self, frames: np.ndarray) -> Trajectory:
        """The poses of the given frames (each must be present)."""
        idx = np.searchsorted(self.frames, frames)
        if np.any(idx >= len(self.frames)) or np.any(self.frames[np.minimum(idx, len(self) - 1)] != frames):
            raise KeyError("some frames are not in the trajectory")
        return Trajectory(self.poses[idx], np.asarray(frames))
