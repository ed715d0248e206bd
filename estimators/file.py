"""``file``: precomputed trajectories, one file per sequence (``DIR/NN.txt``), camera-0 frame.

``format=kitti`` (default): KITTI pose files, 12 columns (frames 0..N-1) or 13 (frame first).
``format=tum``: TUM files (``timestamp tx ty tz qx qy qz qw``, ``DIR/NN.tum`` or ``DIR/NN.txt``)
whose poses are given the frame of the sequence's ``times.txt`` nearest in time, within
``max_time_diff`` seconds (:func:`kittiodom.tum.to_trajectory`); poses without a frame are
reported (:attr:`FileTrajectorySource.associations`), too few matches are an error.

A :class:`~kittiodom.estimators.base.TrajectorySource`, not an estimator: it reads no scans.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from kittiodom import kitti, tum
from kittiodom.dataset import Sequence
from kittiodom.errors import InputError
from kittiodom.estimators.base import TrajectorySource, configuration
from kittiodom.trajectory import Trajectory


@configuration
class FileConfig:
    dir: str = ""
    """Folder holding one ``NN.txt`` per sequence (camera-0 frame)."""
    format: Literal["kitti", "tum"] = "kitti"
    """File format: KITTI poses (frames by line or first column) or TUM (frames by timestamp)."""
    max_time_diff: float = Field(tum.DEFAULT_MAX_TIME_DIFF, gt=0)
    """TUM only: seconds a pose's timestamp may differ from its frame's time in ``times.txt``."""


class FileTrajectorySource(TrajectorySource):
    """Reads existing trajectories instead of estimating them."""

    name = "file"
    description = "precomputed trajectories DIR/NN.txt (KITTI or TUM format, camera-0 frame); use file:DIR"
    Config = FileConfig
    spec_param = "dir"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.associations: dict[str, dict] = {}
        """Per sequence id, the TUM association report of the last read (TUM files only)."""

    def trajectory_file(self, sequence_id: str) -> Path:
        """``DIR/NN.txt`` (for TUM ``DIR/NN.tum`` when it exists); it may not exist: :meth:`trajectory` says so."""
        if not self.config.dir:
            raise InputError("'file' needs a folder: --estimator file:RESULTS_DIR")
        root = Path(self.config.dir)
        if not root.is_dir():
            raise InputError("results folder not found", root)
        if self.config.format == "tum" and (root / f"{sequence_id}.tum").is_file():
            return root / f"{sequence_id}.tum"
        return root / f"{sequence_id}.txt"

    def trajectory(self, sequence: Sequence) -> Trajectory:
        """The stored camera-0 trajectory of ``sequence``."""
        path = self.trajectory_file(sequence.id)
        if not path.is_file():
            raise InputError(f"no trajectory for sequence {sequence.id}", path)
        if self.config.format == "kitti":
            return kitti.read_poses(path)
        times = sequence.times
        if len(times) != len(sequence):
            raise InputError(f"{len(times)} timestamps for {len(sequence)} frames", sequence.times_file)
        traj, report = tum.to_trajectory(tum.read_tum(path), times, self.config.max_time_diff, path)
        self.associations[sequence.id] = report
        return traj
