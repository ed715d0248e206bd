"""A folder of scans as a one-sequence dataset (``--dataset folder:PATH``).

::

    PATH/                       scans here, or in PATH/scans/ or PATH/velodyne/ (first with any)
      *.bin | *.pcd | *.ply     one scan a file (.bin as KITTI: float32 x y z reflectance)
      times.txt                 optional: times in seconds, one per scan or one per frame number
      poses.txt                 optional ground truth, KITTI format: one pose per scan in scan order,
                                or one per frame number (line i: frame i)
      poses.tum                 optional ground truth, TUM format (also groundtruth.txt): matched
                                to the scans by time within ``max_time_diff`` seconds
      calib.txt                 optional: a KITTI ``Tr:`` line (scan frame → pose frame); default
                                identity, i.e. the poses are those of the scanner
      dataset.json              optional manifest overriding the defaults (all keys optional):
                                {"id": "00", "scans": "scans", "sort": "name" | "timestamp",
                                 "timestamp_unit": "s" | "ms" | "us" | "ns",
                                 "ground_truth": "poses.txt", "ground_truth_format": "kitti" | "tum",
                                 "max_time_diff": 0.01}

Frame numbers: scans whose names are whole numbers (``000094.bin``, ``95.pcd``) keep them as
their frame numbers, so missing numbers are gaps (``evaluate`` never registers across one);
other names make frames 0..N-1 in name order (``sort: name``, default) or in the order of the
timestamps the names spell (``sort: timestamp``, e.g. ``1317384506.123.pcd`` or
``1564718063503232284.pcd`` with ``timestamp_unit: ns``; these are then the scan times).
A per-line file (``times.txt``, a KITTI ``poses.txt``, a KITTI estimate) holding exactly one line
per scan gives the scans' values in scan order; any other length is indexed by frame number,
line i for frame i, as in the KITTI layout (:meth:`FolderSequence.line_frames`).
Scan times: ``times.txt``, else the name timestamps, else 0.1 s per frame number. Everything is
read on first use, like :class:`kittiodom.dataset.Sequence`, whose interface
:class:`FolderSequence` keeps, so ``evaluate`` and ``prepare`` take either.
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import numpy as np

from kittiodom import kitti, tum
from kittiodom.dataset import KittiOdometry, Sequence, parse_sequences
from kittiodom.errors import InputError
from kittiodom.trajectory import Trajectory

SCAN_SUFFIXES = (".bin", ".pcd", ".ply")
MANIFEST = "dataset.json"
PREFIX = "folder:"
INTENSITY_FIELDS = ("intensity", "scalar_intensity", "reflectance", "remission", "scalar_reflectance")
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_KEYS = {"id", "scans", "sort", "timestamp_unit", "ground_truth", "ground_truth_format", "max_time_diff"}


def read_points(path: str | os.PathLike) -> np.ndarray:
    """(N, 4) float32 ``x y z reflectance`` of a ``.bin`` (KITTI), ``.pcd`` or ``.ply`` scan, in its own frame.

    For PCD/PLY the reflectance is the first field named like intensity (``intensity``,
    ``reflectance``, …), else 0. An empty or non-finite scan is an :class:`InputError`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return kitti.check_scan(kitti.read_scan(path), path)
    if suffix not in (".pcd", ".ply"):
        raise InputError(f"unsupported scan format {suffix or '(none)'!r}: use .bin (KITTI), .pcd or .ply", path)
    if not path.is_file():
        raise InputError("scan file not found", path)
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.t.io.read_point_cloud(str(path))
    names = set(cloud.point)
    if "positions" not in names or len(cloud.point.positions) == 0:
        raise InputError(f"scan holds no point (empty, or not a valid {suffix[1:]} file)", path)
    xyz = cloud.point.positions.numpy()
    points = np.zeros((len(xyz), 4), np.float32)
    points[:, :3] = xyz
    field = next((f for f in INTENSITY_FIELDS if f in names), None)
    if field is not None:
        points[:, 3] = cloud.point[field].numpy().reshape(len(xyz), -1)[:, 0]
    return kitti.check_scan(points, path)


def scan_size_problem(path: Path) -> str | None:
    """Why a scan file is unusable from its size alone (``None`` when it may be fine)."""
    size = path.stat().st_size
    if size == 0:
        return "empty scan file"
    if path.suffix.lower() == ".bin" and size % kitti.POINT_BYTES:
        return f"corrupt scan: {size} bytes is not a positive multiple of 16 (x y z r float32)"
    return None


def _stamp(name: str) -> float | None:
    try:
        return float(name)
    except ValueError:
        return None


class FolderSequence(Sequence):
    """The one sequence of a scan folder (see the module docstring for the layout)."""

    odometry_benchmark = False

    @property
    def pose_frame(self) -> str:
        """camera-0 with a ``calib.txt``; the scanner's own without one (``Tr`` = I)."""
        return "camera-0" if self.calib_file.is_file() else "scanner"

    def __init__(self, root: Path, manifest: dict | None = None):
        self.manifest = dict(manifest or {})
        self.root = Path(root)
        self.id = str(self.manifest.get("id", "00"))
        self.dir = self.root
        self.calib_file = self.root / "calib.txt"
        self.times_file = self.root / "times.txt"
        self.labels_dir = self.root / "labels"
        self.velodyne_dir = self._scan_dir()
        self.gt_format = self.manifest.get("ground_truth_format")
        gt = self.manifest.get("ground_truth")
        if gt is None:
            for name, fmt in (("poses.txt", "kitti"), ("poses.tum", "tum"), ("groundtruth.txt", "tum")):
                if (self.root / name).is_file():
                    gt, self.gt_format = name, self.gt_format or fmt
                    break
        self.poses_file = self.root / (gt or "poses.txt")
        if self.gt_format is None:
            self.gt_format = "tum" if self.poses_file.suffix == ".tum" else "kitti"
        self.max_time_diff = float(self.manifest.get("max_time_diff", tum.DEFAULT_MAX_TIME_DIFF))
        self.association: dict | None = None
        """The TUM ground truth's association report, once read."""

    def __repr__(self) -> str:
        return f"FolderSequence({str(self.root)!r})"

    def _scan_dir(self) -> Path:
        if "scans" in self.manifest:
            return self.root / str(self.manifest["scans"])
        for d in (self.root, self.root / "scans", self.root / "velodyne"):
            if d.is_dir() and any(p.suffix.lower() in SCAN_SUFFIXES for p in d.iterdir()):
                return d
        return self.root

    @functools.cached_property
    def scan_files(self) -> list[Path]:
        """The scan files, in frame order."""
        if not self.velodyne_dir.is_dir():
            raise InputError("scan folder not found", self.velodyne_dir)
        files = [p for p in self.velodyne_dir.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and p.is_file()]
        if self.manifest.get("sort", "name") == "timestamp":
            bad = [p.name for p in files if _stamp(p.stem) is None]
            if bad:
                raise InputError(f"sort 'timestamp': scan name {bad[0]!r} is not a timestamp", self.velodyne_dir)
            files.sort(key=lambda p: (_stamp(p.stem), p.name))
        elif files and all(p.stem.isdigit() for p in files):
            files.sort(key=lambda p: (int(p.stem), p.name))
            same = [(a.name, b.name) for a, b in zip(files[:-1], files[1:], strict=True) if int(a.stem) == int(b.stem)]
            if same:
                raise InputError(f"scans {same[0][0]} and {same[0][1]} name the same frame number", self.velodyne_dir)
        else:
            files.sort(key=lambda p: p.name)
        return files

    @functools.cached_property
    def numbered(self) -> bool:
        """True when the scans' names are their frame numbers (every name a whole number, ``sort: name``)."""
        return (self.manifest.get("sort", "name") == "name" and bool(self.scan_files)
                and all(p.stem.isdigit() for p in self.scan_files))

    @functools.cached_property
    def scan_frames(self) -> np.ndarray:
        """Frame number of each scan, sorted: the numbers of the names (:attr:`numbered`), else 0..N-1."""
        if self.numbered:
            return np.array([int(p.stem) for p in self.scan_files], dtype=np.int64)
        return np.arange(len(self.scan_files), dtype=np.int64)

    @functools.cached_property
    def _files_by_frame(self) -> dict[int, Path]:
        return dict(zip((int(f) for f in self.scan_frames), self.scan_files, strict=True))

    def __len__(self) -> int:
        """Frames 0 through the last scan's frame number (the scans themselves when not numbered)."""
        return int(self.scan_frames[-1]) + 1 if len(self.scan_frames) else 0

    def line_frames(self, lines: int) -> np.ndarray:
        """The frames a per-line file of ``lines`` lines describes: the scans in order when it has one
        line per scan, else frames 0..lines-1 (line i: frame i, as in the KITTI layout)."""
        if lines == len(self.scan_frames):
            return self.scan_frames
        return np.arange(lines, dtype=np.int64)

    def scan_file(self, frame: int) -> Path:
        found = self._files_by_frame.get(int(frame))
        return found if found is not None else self.velodyne_dir / f"{int(frame):06d}.bin"

    def scan(self, frame: int, mmap: bool = False) -> np.ndarray:
        """Scan of ``frame`` as (N, 4) float32 ``x y z reflectance`` (scanner frame)."""
        if int(frame) not in self._files_by_frame:
            raise InputError(f"no scan of frame {int(frame)} in the folder", self.velodyne_dir)
        return read_points(self.scan_file(frame))

    @functools.cached_property
    def times(self) -> np.ndarray:
        """Scan times in seconds indexed by frame number (NaN for frames without a scan or a time):
        ``times.txt``, the name timestamps (``sort: timestamp``), or 0.1 s per frame number."""
        if self.times_file.is_file():
            times = kitti.read_times(self.times_file)
            if len(times) == len(self.scan_frames):
                out = np.full(len(self), np.nan)
                out[self.scan_frames] = times
                return out
            if len(times) < len(self):
                raise InputError(f"{len(times)} timestamps: neither one per scan ({len(self.scan_frames)}) nor one "
                                 f"per frame up to the last scan's frame {len(self) - 1}", self.times_file)
            return times
        if self.manifest.get("sort", "name") == "timestamp":
            unit = _UNITS[self.manifest.get("timestamp_unit", "s")]
            return np.array([_stamp(p.stem) for p in self.scan_files]) * unit
        return np.arange(len(self)) * 0.1

    def timed_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """``(frames, times)`` of the scans: what a TUM trajectory's stamps are matched to."""
        return self.scan_frames, self.times[self.scan_frames]

    @functools.cached_property
    def ground_truth(self) -> Trajectory:
        """Ground-truth poses of the scans' frames (KITTI: by line, :meth:`line_frames`; TUM: by time).

        Sparse (the scans' frames only) when the file has one pose per scan and the scans skip numbers.
        """
        if not self.has_poses:
            raise InputError(f"sequence {self.id} has no ground truth", self.poses_file)
        if self.gt_format == "kitti":
            traj = kitti.read_poses(self.poses_file)
            if traj.is_dense:
                traj = Trajectory(traj.poses, self.line_frames(len(traj)))
            missing = np.setdiff1d(self.scan_frames, traj.frames)
            if len(missing):
                raise InputError(f"ground truth has {len(traj)} poses for {len(self.scan_frames)} scans, none for "
                                 f"frame {int(missing[0])} ({self.scan_file(missing[0]).name}): give one pose per scan, "
                                 "or one per frame number", self.poses_file)
            return traj
        frames, times = self.timed_frames()
        traj, self.association = tum.to_trajectory(tum.read_tum(self.poses_file), times, self.max_time_diff,
                                                   self.poses_file, min_share=0.0)
        if len(traj) != len(frames):
            missing = sorted(set(range(len(frames))) - {int(f) for f in traj.frames})
            raise InputError(f"no ground-truth pose within {self.max_time_diff:g} s of {len(missing)} of {len(frames)} "
                             f"scans (first: {self.scan_files[missing[0]].name})", self.poses_file)
        return Trajectory(traj.poses, frames[traj.frames])

    @functools.cached_property
    def Tr(self) -> np.ndarray:
        """Scanner → pose-frame extrinsic: ``calib.txt``'s ``Tr``, else identity."""
        if self.calib_file.is_file():
            return kitti.read_tr(self.calib_file)
        return np.eye(4)


class FolderDataset:
    """``folder:PATH``: one sequence of scans (see the module docstring)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("dataset folder not found", self.root)
        manifest: dict = {}
        if (self.root / MANIFEST).is_file():
            from kittiodom.atomic import read_json

            manifest = read_json(self.root / MANIFEST, "dataset manifest")
            unknown = set(manifest) - _KEYS
            if unknown:
                raise InputError(f"unknown key {sorted(unknown)[0]!r} (known: {', '.join(sorted(_KEYS))})",
                                 self.root / MANIFEST)
            if manifest.get("sort", "name") not in ("name", "timestamp"):
                raise InputError("'sort' must be 'name' or 'timestamp'", self.root / MANIFEST)
            if manifest.get("timestamp_unit", "s") not in _UNITS:
                raise InputError(f"'timestamp_unit' must be one of {', '.join(_UNITS)}", self.root / MANIFEST)
            if manifest.get("ground_truth_format", "kitti") not in ("kitti", "tum"):
                raise InputError("'ground_truth_format' must be 'kitti' or 'tum'", self.root / MANIFEST)
            if not re.fullmatch(r"[A-Za-z0-9_.+-]+", str(manifest.get("id", "00"))) or set(str(manifest.get("id"))) == {"."}:
                raise InputError("'id' may hold letters, digits and . _ + - only, not . or .. alone (it names files)",
                                 self.root / MANIFEST)
        self.seq = FolderSequence(self.root, manifest)
        if not self.seq.scan_files:
            raise InputError(f"no scans ({', '.join(SCAN_SUFFIXES)}) in the folder", self.seq.velodyne_dir)

    def __repr__(self) -> str:
        return f"FolderDataset({str(self.root)!r})"

    def sequence_ids(self) -> list[str]:
        return [self.seq.id]

    def sequence(self, sequence_id: str | int) -> FolderSequence:
        if str(sequence_id) != self.seq.id:
            raise InputError(f"sequence {sequence_id} not found: the folder is sequence {self.seq.id}", self.root)
        return self.seq

    def __getitem__(self, sequence_id: str | int) -> FolderSequence:
        return self.sequence(sequence_id)


def dataset_root(spec: str | os.PathLike) -> Path:
    """The folder a ``--dataset`` spec names (a KITTI_ROOT, the scans of ``folder:PATH``, ``kitti360:ROOT``, or
    the folder of ``bag:PATH``: :func:`kittiodom.bag_dataset.bag_root`)."""
    from kittiodom import bag_dataset, kitti360_dataset

    if str(spec).startswith(bag_dataset.PREFIX):
        return bag_dataset.bag_root(str(spec))
    for prefix in (PREFIX, kitti360_dataset.PREFIX):
        if str(spec).startswith(prefix):
            return Path(str(spec)[len(prefix):])
    return Path(spec)


def open_dataset(spec: str | os.PathLike) -> KittiOdometry | FolderDataset:
    """``folder:PATH`` → :class:`FolderDataset`; ``kitti360:ROOT`` → a
    :class:`kittiodom.kitti360_dataset.Kitti360Dataset`; ``bag:PATH[?…]`` → a
    :class:`kittiodom.bag_dataset.BagDataset`; anything else a KITTI_ROOT (:class:`KittiOdometry`)."""
    from kittiodom import bag_dataset, kitti360_dataset

    text = os.fspath(spec)
    if text.startswith(PREFIX):
        return FolderDataset(text[len(PREFIX):])
    if text.startswith(kitti360_dataset.PREFIX):
        return kitti360_dataset.Kitti360Dataset(text[len(kitti360_dataset.PREFIX):])
    if text.startswith(bag_dataset.PREFIX):
        return bag_dataset.BagDataset(text)
    return KittiOdometry(text)


def select_sequences(dataset: KittiOdometry | FolderDataset, specs: list[str] | str | None) -> list[str]:
    """Sequence ids to process: ``specs`` parsed (``00-10``); for a folder its one sequence by default; for
    ``kitti360:ROOT`` drive numbers (:meth:`kittiodom.kitti360_dataset.Kitti360Dataset.select`), every drive by default;
    for ``bag:PATH`` its one sequence (:meth:`kittiodom.bag_dataset.BagDataset.select`)."""
    from kittiodom import bag_dataset, kitti360_dataset

    if isinstance(dataset, (kitti360_dataset.Kitti360Dataset, bag_dataset.BagDataset)):
        return dataset.select(specs)
    if isinstance(dataset, FolderDataset):
        if not specs:
            return dataset.sequence_ids()
        specs = [specs] if isinstance(specs, str) else list(specs)
        for s in specs:
            dataset.sequence(s)
        return dataset.sequence_ids()
    if not specs:
        raise InputError("--sequences is required for a KITTI_ROOT dataset")
    return parse_sequences(specs)
