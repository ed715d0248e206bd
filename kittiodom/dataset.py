"""The KITTI odometry folder layout, read lazily.

::

    ROOT/poses/NN.txt                     ground truth (camera-0 frame), optional (00–10 only)
    ROOT/sequences/NN/calib.txt           Tr (velodyne → camera-0)
    ROOT/sequences/NN/times.txt           timestamps, optional
    ROOT/sequences/NN/velodyne/FFFFFF.bin scans, possibly only some frames
    ROOT/sequences/NN/labels/FFFFFF.label SemanticKITTI labels, optional
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import numpy as np

from kittiodom import kitti
from kittiodom.errors import InputError
from kittiodom.labels import camera_to_lidar, frame_to_frame
from kittiodom.trajectory import Trajectory

_SCAN_NAME = re.compile(r"^(\d{6})\.bin$")


def parse_sequences(specs: list[str] | str) -> list[str]:
    """Parse sequence arguments: ``["09", "10"]``, ``["00-10"]``, ``"00,02,05-07"``.

    Returns two-digit ids, in the given order, without repeats.
    """
    if isinstance(specs, str):
        specs = [specs]
    out: list[str] = []
    for spec in specs:
        for part in str(spec).replace(",", " ").split():
            m = re.fullmatch(r"(\d{1,2})(?:-(\d{1,2}))?", part)
            if not m:
                raise InputError(f"invalid sequence {part!r} (expected NN or NN-MM)")
            lo = int(m.group(1))
            hi = int(m.group(2)) if m.group(2) is not None else lo
            if hi < lo:
                raise InputError(f"invalid sequence range {part!r}")
            for n in range(lo, hi + 1):
                if f"{n:02d}" not in out:
                    out.append(f"{n:02d}")
    if not out:
        raise InputError("no sequence given")
    return out


class Sequence:
    """One odometry sequence; every file is read on first use."""

    odometry_benchmark = True
    """A sequence of the KITTI odometry layout: its id names the benchmark's sequence (public ground
    truth for 00–10) and its ``times.txt`` holds one time per scan. Other datasets' sequences say ``False``."""

    @property
    def pose_frame(self) -> str:
        """The frame of the poses (:data:`kittiodom.eval.style.POSE_FRAMES`): KITTI's camera-0."""
        return "camera-0"

    def __init__(self, root: Path, sequence_id: str):
        self.root = Path(root)
        self.id = f"{int(sequence_id):02d}"
        self.dir = self.root / "sequences" / self.id
        self.poses_file = self.root / "poses" / f"{self.id}.txt"
        self.calib_file = self.dir / "calib.txt"
        self.times_file = self.dir / "times.txt"
        self.velodyne_dir = self.dir / "velodyne"
        self.labels_dir = self.dir / "labels"

    def __repr__(self) -> str:
        return f"Sequence({str(self.root)!r}, {self.id!r})"

    @property
    def has_poses(self) -> bool:
        """True when ground truth ``poses/NN.txt`` exists."""
        return self.poses_file.is_file()

    @functools.cached_property
    def ground_truth(self) -> Trajectory:
        """Ground-truth camera-0 poses ``P_i`` as a trajectory."""
        if not self.has_poses:
            raise InputError(f"sequence {self.id} has no ground truth", self.poses_file)
        return kitti.read_poses(self.poses_file)

    @property
    def poses(self) -> np.ndarray:
        """Ground-truth camera-0 poses ``P_i``, (N, 4, 4)."""
        return self.ground_truth.poses

    @functools.cached_property
    def Tr(self) -> np.ndarray:
        """Velodyne → camera-0 extrinsic (4x4)."""
        return kitti.read_tr(self.calib_file)

    @property
    def lidar_poses(self) -> np.ndarray:
        """Ground-truth velodyne poses ``Q_i = Tr⁻¹ P_i Tr``, (N, 4, 4)."""
        return camera_to_lidar(self.poses, self.Tr)

    def labels(self, frame: str = "velodyne") -> np.ndarray:
        """Frame-to-frame labels ``T_{i,i+1}``, (N-1, 4, 4), in the ``velodyne`` or ``camera`` frame."""
        if frame == "velodyne":
            return frame_to_frame(self.lidar_poses)
        if frame == "camera":
            return frame_to_frame(self.poses)
        raise ValueError(f"frame must be 'velodyne' or 'camera', not {frame!r}")

    @functools.cached_property
    def scan_frames(self) -> np.ndarray:
        """Sorted frame indices that have a velodyne file (may be sparse or empty)."""
        if not self.velodyne_dir.is_dir():
            return np.zeros(0, dtype=np.int64)
        ids = [int(m.group(1)) for name in os.listdir(self.velodyne_dir) if (m := _SCAN_NAME.match(name))]
        return np.array(sorted(ids), dtype=np.int64)

    @property
    def has_scans(self) -> bool:
        return len(self.scan_frames) > 0

    @functools.cached_property
    def times(self) -> np.ndarray:
        """Timestamps in seconds; 0.1 s spacing when ``times.txt`` is missing."""
        if self.times_file.is_file():
            return kitti.read_times(self.times_file)
        return np.arange(len(self)) * 0.1

    def timed_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """``(frames, times)``: every frame and its time (what TUM stamps are matched to); one time per frame."""
        if len(self.times) != len(self):
            raise InputError(f"{len(self.times)} timestamps for {len(self)} frames", self.times_file)
        return np.arange(len(self.times), dtype=np.int64), self.times

    def line_frames(self, lines: int) -> np.ndarray:
        """The frames a per-line file (KITTI poses) of ``lines`` lines describes: line i is frame i."""
        return np.arange(lines, dtype=np.int64)

    def __len__(self) -> int:
        """Number of frames: from the ground truth, else from the scans."""
        if self.has_poses:
            return len(self.ground_truth)
        if self.has_scans:
            return int(self.scan_frames[-1]) + 1
        return 0

    def scan_file(self, frame: int) -> Path:
        return self.velodyne_dir / f"{int(frame):06d}.bin"

    def scan(self, frame: int, mmap: bool = False) -> np.ndarray:
        """Scan of ``frame`` as (N, 4) float32 ``x y z reflectance`` (velodyne frame).

        An empty scan or one with non-finite coordinates is an :class:`InputError`
        (:func:`kittiodom.kitti.check_scan`): a bad frame for every command alike.
        """
        path = self.scan_file(frame)
        return kitti.check_scan(kitti.read_scan(path, mmap=mmap), path)

    def label_file(self, frame: int) -> Path:
        return self.labels_dir / f"{int(frame):06d}.label"

    def semantic_labels(self, frame: int) -> np.ndarray:
        """SemanticKITTI class ids (N,) uint16 of ``frame``'s points."""
        return (kitti.read_label(self.label_file(frame)) & 0xFFFF).astype(np.uint16)


class KittiOdometry:
    """A KITTI odometry root: the folder holding ``poses/`` and ``sequences/``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("a file, not a dataset folder (give the KITTI root holding poses/ and sequences/)"
                             if self.root.exists() else "dataset folder not found", self.root)
        if not (self.root / "poses").is_dir() and not (self.root / "sequences").is_dir():
            raise InputError("not a KITTI odometry root (no poses/ or sequences/ inside)", self.root)

    def __repr__(self) -> str:
        return f"KittiOdometry({str(self.root)!r})"

    def sequence_ids(self) -> list[str]:
        """Ids of the sequences that have ground truth or a sequence folder."""
        ids = set()
        if (self.root / "poses").is_dir():
            ids |= {p.stem for p in (self.root / "poses").glob("[0-9][0-9].txt")}
        if (self.root / "sequences").is_dir():
            ids |= {p.name for p in (self.root / "sequences").iterdir() if re.fullmatch(r"\d\d", p.name)}
        return sorted(ids)

    def sequence(self, sequence_id: str | int) -> Sequence:
        """One sequence; an error if it has neither ground truth nor a folder."""
        seq = Sequence(self.root, str(sequence_id))
        if not seq.has_poses and not seq.dir.is_dir():
            raise InputError(
                f"sequence {seq.id} not found (no poses/{seq.id}.txt, no sequences/{seq.id}/)",
                self.root,
            )
        return seq

    def __getitem__(self, sequence_id: str | int) -> Sequence:
        return self.sequence(sequence_id)
