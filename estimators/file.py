"""``file``: precomputed trajectories, as other tools write them (``file:PATH``).

``PATH`` is a folder with one file per sequence, or a single file. In a folder, the file of
sequence ``NN`` is the first that exists of ``NN.txt``, ``NN_poses_kitti.txt`` (KISS-ICP),
``NN.tum``, ``NN_poses_tum.txt`` (TUM files first with ``format=tum``). A single file serves the
sequence its name starts with (``00.txt``, ``00_poses_kitti.txt``), or the one sequence evaluated
when its name has no id. ``~`` is expanded.

``format=auto`` (default) tells the format from the content: 12 or 13 numbers a line is a KITTI
pose file (frames 0..N-1, or the frame first), 8 a TUM file (``timestamp tx ty tz qx qy qz qw``,
``#`` comments allowed), whose poses are given the frame of the sequence's ``times.txt`` nearest
in time, within ``max_time_diff`` seconds (:func:`kittiodom.tum.to_trajectory`); ``kitti`` and
``tum`` force one. ``frame=camera`` (default): the poses are KITTI's camera-0 poses;
``frame=velodyne``: they are LiDAR poses ``Q_i``, converted with the sequence's ``Tr`` into
``P_i = Tr Q_i Tr⁻¹`` (``docs/conventions.md``).

A :class:`~kittiodom.estimators.base.TrajectorySource`, not an estimator: it reads no scans.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from kittiodom import kitti, tum
from kittiodom.config import Field
from kittiodom.dataset import Sequence
from kittiodom.errors import InputError
from kittiodom.estimators.base import TrajectorySource, configuration
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import inverse

KITTI_NAMES = ("{}.txt", "{}_poses_kitti.txt")
TUM_NAMES = ("{}.tum", "{}_poses_tum.txt")
_LEADING_ID = re.compile(r"^(\d{2})(?:\.|_)")


@configuration
class FileConfig:
    dir: str = ""
    """Folder of per-sequence files, or one file (KITTI or TUM poses)."""
    format: Literal["auto", "kitti", "tum"] = "auto"
    """File format: told from the content (``auto``), KITTI poses, or TUM (frames by timestamp)."""
    frame: Literal["camera", "velodyne"] = "camera"
    """The frame of the poses: KITTI's camera-0, or the LiDAR's (converted with the sequence's ``Tr``)."""
    max_time_diff: float = Field(tum.DEFAULT_MAX_TIME_DIFF, gt=0)
    """TUM only: seconds a pose's timestamp may differ from its frame's time in ``times.txt``."""


def detect_format(path: Path) -> str:
    """``kitti`` or ``tum`` from the first line of ``path`` that holds numbers (``#`` lines skipped)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for number, line in enumerate(f, start=1):
                text = line.strip()
                if not text or text.startswith("#"):
                    continue
                count = len(text.replace(",", " ").split())
                if count in (12, 13):
                    return "kitti"
                if count == tum.COLUMNS:
                    return "tum"
                raise InputError(f"{count} values on a line: neither a KITTI pose file (12 or 13) nor TUM (8)",
                                 path, number)
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path) from None
    raise InputError("empty trajectory file", path)


class FileTrajectorySource(TrajectorySource):
    """Reads existing trajectories instead of estimating them."""

    name = "file"
    description = ("precomputed trajectories: file:DIR of NN.txt / NN.tum (KISS-ICP's NN_poses_kitti.txt too) "
                   "or file:FILE; KITTI or TUM, camera-0 or frame=velodyne")
    Config = FileConfig
    spec_param = "dir"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.associations: dict[str, dict] = {}
        """Per sequence id, the TUM association report of the last read (TUM files only)."""
        self.formats: dict[str, str] = {}
        """Per sequence id, the format its file was read as (``kitti`` or ``tum``)."""
        self.served: str | None = None
        """The sequence a single file without an id in its name was read for (it serves one)."""

    @property
    def root(self) -> Path:
        """The folder or file given, ``~`` expanded."""
        if not self.config.dir:
            raise InputError("'file' needs a folder or a file: --estimator file:RESULTS")
        return Path(self.config.dir).expanduser()

    def trajectory_file(self, sequence_id: str) -> Path:
        """The file holding ``sequence_id``'s trajectory; it may not exist: :meth:`trajectory` says so."""
        root = self.root
        if root.is_file():
            match = _LEADING_ID.match(root.name)
            if match and match.group(1) != sequence_id:
                raise InputError(f"this file holds sequence {match.group(1)}, not {sequence_id} "
                                 "(give a folder for several sequences)", root)
            if not match:
                if self.served not in (None, sequence_id):
                    raise InputError(f"one file serves one sequence ({self.served}), not {sequence_id} as well: "
                                     "give a folder, or --sequences with one id", root)
                self.served = sequence_id
            return root
        if not root.exists():
            raise InputError("trajectory folder or file not found", root)
        if not root.is_dir():
            raise InputError("not a folder or a regular file", root)
        names = (*TUM_NAMES, *KITTI_NAMES) if self.config.format == "tum" else (*KITTI_NAMES, *TUM_NAMES)
        for pattern in names:
            candidate = root / pattern.format(sequence_id)
            if candidate.is_file():
                return candidate
        return root / f"{sequence_id}.txt"

    def trajectory(self, sequence: Sequence) -> Trajectory:
        """The stored trajectory of ``sequence``, in camera-0 poses."""
        path = self.trajectory_file(sequence.id)
        if not path.is_file():
            others = ", ".join(p.format(sequence.id) for p in (*KITTI_NAMES, *TUM_NAMES) if p.format(sequence.id) != path.name)
            raise InputError(f"no trajectory for sequence {sequence.id} (nor {others} beside it)", path)
        fmt = detect_format(path) if self.config.format == "auto" else self.config.format
        self.formats[sequence.id] = fmt
        if fmt == "kitti":
            traj = kitti.read_poses(path)
            if traj.is_dense:  # a scan folder's file of one pose per scan holds the scans' frames
                traj = Trajectory(traj.poses, sequence.line_frames(len(traj)))
        else:
            frames, times = sequence.timed_frames()
            traj, report = tum.to_trajectory(tum.read_tum(path), times, self.config.max_time_diff, path)
            traj = Trajectory(traj.poses, frames[traj.frames])
            self.associations[sequence.id] = report
        if self.config.frame == "velodyne":
            Tr = sequence.Tr
            traj = Trajectory(Tr @ traj.poses @ inverse(Tr), traj.frames)
        return traj
