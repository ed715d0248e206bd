"""``file``: precomputed trajectories in KITTI format (``DIR/NN.txt``, camera-0 frame)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from kittiodom.estimators.base import Estimator

from kittiodom import kitti
from kittiodom.dataset import Sequence
from kittiodom.errors import InputError
from kittiodom.trajectory import Trajectory


@dataclass
class FileConfig:
    dir: str = ""
    """Folder holding one ``NN.txt`` per sequence (KITTI pose format, camera-0 frame)."""


class FileEstimator(Estimator):
    """Reads existing trajectories instead of estimating them."""

    name = "file"
    description = "precomputed trajectories DIR/NN.txt (KITTI format, camera-0 frame); use file:DIR"
    Config = FileConfig
    input_kind = "none"
    spec_param = "dir"

    def trajectory_file(self, sequence_id: str) -> Path:
        if not self.config.dir:
            raise InputError("estimator 'file' needs a folder: --estimator file:RESULTS_DIR")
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
