"""``file``: precomputed trajectories in KITTI format (``DIR/NN.txt``, camera-0 frame).

A :class:`~kittiodom.estimators.base.TrajectorySource`, not an estimator: it reads no scans.
"""

from __future__ import annotations

from pathlib import Path

from kittiodom import kitti
from kittiodom.dataset import Sequence
from kittiodom.errors import InputError
from kittiodom.estimators.base import TrajectorySource, configuration
from kittiodom.trajectory import Trajectory


@configuration
class FileConfig:
    dir: str = ""
    """Folder holding one ``NN.txt`` per sequence (KITTI pose format, camera-0 frame)."""


class FileTrajectorySource(TrajectorySource):
    """Reads existing trajectories instead of estimating them."""

    name = "file"
    description = "precomputed trajectories DIR/NN.txt (KITTI format, camera-0 frame); use file:DIR"
    Config = FileConfig
    spec_param = "dir"

    def trajectory_file(self, sequence_id: str) -> Path:
        """``DIR/NN.txt`` (it may not exist; :meth:`trajectory` says so)."""
        if not self.config.dir:
            raise InputError("'file' needs a folder: --estimator file:RESULTS_DIR")
        root = Path(self.config.dir)
        if not root.is_dir():
            raise InputError("results folder not found", root)
        return root / f"{sequence_id}.txt"

    def trajectory(self, sequence: Sequence) -> Trajectory:
        """The stored camera-0 trajectory of ``sequence``."""
        path = self.trajectory_file(sequence.id)
        if not path.is_file():
            raise InputError(f"no trajectory for sequence {sequence.id}", path)
        return kitti.read_poses(path)
