"""The KITTI-360 layout as a dataset (``--dataset kitti360:ROOT``), read lazily.

::

    ROOT/data_3d_raw/DATE_drive_DDDD_sync/velodyne_points/data/FFFFFFFFFF.bin   scans (10-digit frame ids,
                                                                                 float32 x y z reflectance)
    ROOT/data_3d_raw/DATE_drive_DDDD_sync/velodyne_points/timestamps.txt        optional: one date-time a
                                                                                 line, line i = frame i
    ROOT/data_poses/DATE_drive_DDDD_sync/cam0_to_world.txt    ground truth: frame id + 16 numbers (4x4,
                                                              rectified camera-0 → world); used when present
    ROOT/data_poses/DATE_drive_DDDD_sync/poses.txt            … else: frame id + 12 numbers (3x4, IMU/GPS
                                                              pose frame → world), with calib_cam_to_pose.txt
    ROOT/calibration/calib_cam_to_velo.txt                    12 numbers (3x4): camera-0 (unrectified) → velodyne
    ROOT/calibration/calib_cam_to_pose.txt                    ``image_00: 12 numbers`` …: camera → IMU/GPS pose frame
    ROOT/calibration/perspective.txt                          optional: ``R_rect_00: 9 numbers``, the rectifying
                                                              rotation of camera 0 (identity without the file)

Frames (4x4 homogeneous, metres): ``v`` velodyne, ``c`` unrectified camera 0, ``r`` rectified
camera 0 (KITTI's camera-0: x right, y down, z forward), ``p`` the IMU/GPS pose frame, ``w`` the
KITTI-360 world. With ``X_r = R_rect X_c``:

- ``Tr`` (velodyne → camera-0) ``= R_rect · calib_cam_to_velo⁻¹``;
- ground truth ``P_i`` (camera-0 of frame i → world) ``= cam0_to_world_i``, or
  ``poses_i · cam_to_pose[image_00] · R_rect⁻¹`` from ``poses.txt``;
- an estimator's LiDAR poses ``Q_i`` become ``P_i = Tr Q_i Tr⁻¹`` as for KITTI.

Nothing is rebased: ``evaluate`` anchors every piece of a trajectory on its own ground truth.

Sequence ids are the 4-digit drive numbers (``0000``, ``0002`` …, ``0010``); ``--sequences``
also takes ``0``, ``00``, ``2``, ranges (``00-10``: the drives present in that range) and drive folder
names. Frame numbers are the 10-digit ids of the scan files and may skip numbers (gaps). KITTI-360's
poses leave out frames (where the car stood still): a pose without a scan is fine (it is never
used); a scan without a pose is left out of the run (:attr:`Kitti360Sequence.scan_frames`), so the
frames around it are a gap, never registered across and scored as separate pieces.
"""

from __future__ import annotations

import datetime
import functools
import os
import re
from pathlib import Path

import numpy as np

from kittiodom import kitti
from kittiodom.dataset import Sequence
from kittiodom.errors import InputError
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import RIGID_TOLERANCE, rigidity_error

PREFIX = "kitti360:"
RAW_DIR = "data_3d_raw"
POSES_DIR = "data_poses"
CALIB_DIR = "calibration"
DRIVE_NAME = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
_SCAN_NAME = re.compile(r"^(\d{10})\.bin$")
_STAMP = re.compile(r"^(\d{4})-(\d{2})-(\d{2})[ T](\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")
_ID = re.compile(r"(\d{1,4})(?:-(\d{1,4}))?")


# --- reading the files ---------------------------------------------------------------------


def _lines(path: Path, what: str) -> list[str]:
    """The lines of a text file, trailing blank lines dropped; a missing, unreadable or empty file is an error."""
    lines = kitti.read_text(path, what).splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputError(f"empty {what} file", path)
    return lines


def _numbers(tokens: list[str], path: Path, line: int) -> np.ndarray:
    """``tokens`` as finite float64 numbers, or an error naming ``path:line``."""
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_number(t))
        raise InputError(f"not a number: {bad!r}", path, line) from None
    if not np.isfinite(values).all():
        raise InputError("NaN or infinite value", path, line)
    return values


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _check_rigid(M: np.ndarray, path: Path, line: int | None, what: str) -> None:
    err = float(rigidity_error(M))
    if err >= RIGID_TOLERANCE:
        raise InputError(f"{what} is not a rigid transform (|RᵀR − I| = {err:.3g}, det = {np.linalg.det(M[:3, :3]):.4g})",
                         path, line)


def read_indexed_poses(path: str | os.PathLike, rows: int) -> Trajectory:
    """A KITTI-360 pose file: each line a frame id and a ``rows``x4 matrix, row-major.

    ``rows = 3``: ``poses.txt`` (13 values a line; the IMU/GPS pose frame → world);
    ``rows = 4``: ``cam0_to_world.txt`` (17 values; the last matrix row must be ``0 0 0 1``).
    Frame ids must be non-negative integers, strictly increasing; they may skip numbers (a sparse
    trajectory). Every bad line is an :class:`InputError` naming the file and the line.
    """
    path = Path(path)
    width = 1 + 4 * rows
    lines = _lines(path, "pose")
    counts = [len(line.split()) for line in lines]
    for number, count in enumerate(counts, start=1):
        if count != width:
            raise InputError(f"expected {width} values (a frame id and the {4 * rows} numbers of a {rows}x4 matrix), "
                             f"found {count}", path, number)
    try:
        values = np.array(" ".join(lines).split(), dtype=np.float64).reshape(len(lines), width)
    except ValueError:
        values = np.stack([_numbers(line.split(), path, n) for n, line in enumerate(lines, start=1)])
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        raise InputError("NaN or infinite value", path, int(np.argmax(bad)) + 1)
    ids = values[:, 0]
    odd = (ids != np.round(ids)) | (ids < 0)
    if odd.any():
        i = int(np.argmax(odd))
        raise InputError(f"frame id {lines[i].split()[0]!r} is not a non-negative integer", path, i + 1)
    frames = ids.astype(np.int64)
    if len(frames) > 1 and np.any(np.diff(frames) <= 0):
        i = int(np.argmax(np.diff(frames) <= 0)) + 1
        raise InputError(f"frame id {frames[i]} does not increase (the line before has {frames[i - 1]})", path, i + 1)
    poses = np.tile(np.eye(4), (len(frames), 1, 1))
    poses[:, :rows, :] = values[:, 1:].reshape(-1, rows, 4)
    if rows == 4:
        last = np.any(poses[:, 3, :] != np.array([0.0, 0.0, 0.0, 1.0]), axis=1)
        if last.any():
            i = int(np.argmax(last))
            raise InputError(f"the matrix's last row is {' '.join(lines[i].split()[13:])}, not 0 0 0 1", path, i + 1)
    err = rigidity_error(poses)
    if np.any(err >= RIGID_TOLERANCE):
        i = int(np.argmax(err >= RIGID_TOLERANCE))
        _check_rigid(poses[i], path, i + 1, "pose")
    return Trajectory(poses, frames)


def read_rigid(path: str | os.PathLike) -> np.ndarray:
    """A rigid 4x4 transform from 12 numbers: one line (KITTI-360's ``calib_cam_to_velo.txt``), or 3 lines of
    4 (a 4th line ``0 0 0 1`` allowed)."""
    path = Path(path)
    lines = [(n, line.split()) for n, line in enumerate(_lines(path, "calibration"), start=1) if line.strip()]
    counts = [len(tokens) for _, tokens in lines]
    if counts[0] == 12:
        if len(lines) > 1:
            raise InputError("expected the 12 values of a 3x4 matrix on one line, found more lines", path, lines[1][0])
    elif counts[0] == 4:
        for (n, _), count in zip(lines, counts, strict=True):
            if count != 4:
                raise InputError(f"expected 4 values (one row of a 3x4 matrix), found {count}", path, n)
        if len(lines) not in (3, 4):
            raise InputError(f"expected 3 rows of 4 values, found {len(lines)}", path, lines[-1][0])
    else:
        raise InputError(f"expected 12 values (a 3x4 matrix, row-major), found {counts[0]}", path, lines[0][0])
    M = np.eye(4)
    rows = np.concatenate([_numbers(tokens, path, n) for n, tokens in lines])
    M[:3, :] = rows[:12].reshape(3, 4)
    if len(rows) == 16 and np.any(rows[12:] != np.array([0.0, 0.0, 0.0, 1.0])):
        raise InputError("the 4th row is not 0 0 0 1", path, lines[3][0])
    _check_rigid(M, path, None, "the calibration")
    return M


def read_keyed(path: str | os.PathLike, key: str, size: int, check_all: bool = False) -> np.ndarray:
    """The ``size`` numbers of the ``KEY: values`` line ``key`` of a calibration file.

    With ``check_all`` every non-blank line must be ``KEY: size numbers`` (``calib_cam_to_pose.txt``);
    else only the line of ``key`` is read (``perspective.txt`` holds lines of other sizes and text).
    """
    path = Path(path)
    found = None
    for number, line in enumerate(_lines(path, "calibration"), start=1):
        if not line.strip():
            continue
        name, sep, rest = line.partition(":")
        if not sep:
            if check_all:
                raise InputError(f"expected '{key}: {size} values' style lines", path, number)
            continue
        if name.strip() != key and not check_all:
            continue
        values = _numbers(rest.split(), path, number)
        if len(values) != size:
            raise InputError(f"expected {size} values after '{name.strip()}:', found {len(values)}", path, number)
        if name.strip() == key and found is None:
            found = values
    if found is None:
        raise InputError(f"no '{key}:' line", path)
    return found


def read_datetimes(path: str | os.PathLike) -> np.ndarray:
    """Seconds since the first line (float64) of a ``timestamps.txt`` of date-times,
    ``2013-05-28 08:46:02.748043318`` (up to 9 fraction digits kept; the times are naive, one time zone)."""
    path = Path(path)
    whole = []
    frac = []
    first: datetime.datetime | None = None
    for number, line in enumerate(_lines(path, "timestamps"), start=1):
        m = _STAMP.match(line.strip())
        if not m:
            raise InputError(f"expected a date-time like '2013-05-28 08:46:02.748043318', found {line.strip()!r}",
                             path, number)
        try:
            stamp = datetime.datetime(*(int(g) for g in m.groups()[:6]))
        except ValueError as exc:
            raise InputError(f"not a valid date-time ({exc}): {line.strip()!r}", path, number) from None
        first = first or stamp
        delta = stamp - first
        whole.append(delta.days * 86400 + delta.seconds)
        frac.append(int((m.group(7) or "0").ljust(9, "0")))
    seconds = np.array(whole, dtype=np.int64) - whole[0]
    nanos = np.array(frac, dtype=np.int64) - frac[0]
    return seconds.astype(np.float64) + nanos.astype(np.float64) * 1e-9


# --- ids ------------------------------------------------------------------------------------


def drive_number(spec: str | int) -> str:
    """The 4-digit drive number a sequence id names: ``0000``, ``0``, ``00``, ``10`` → ``0010``, or a drive
    folder name ``2013_05_28_drive_0010_sync``."""
    text = str(spec).strip()
    m = DRIVE_NAME.match(text)
    if m:
        return m.group(2)
    if re.fullmatch(r"\d{1,4}", text):
        return f"{int(text):04d}"
    raise InputError(f"invalid KITTI-360 sequence {text!r} (expected a drive number such as 0000 or 00, "
                     "or a folder name such as 2013_05_28_drive_0000_sync)")


# --- the dataset ----------------------------------------------------------------------------


class Kitti360Sequence(Sequence):
    """One KITTI-360 drive (see the module docstring for the layout and the frames)."""

    odometry_benchmark = False

    def __init__(self, root: Path, drive: str):
        m = DRIVE_NAME.match(drive)
        if not m:
            raise InputError(f"not a KITTI-360 drive folder name (DATE_drive_DDDD_sync): {drive!r}", root)
        self.root = Path(root)
        self.drive = drive
        self.id = m.group(2)
        self.dir = self.root / RAW_DIR / drive
        self.velodyne_dir = self.dir / "velodyne_points" / "data"
        self.times_file = self.dir / "velodyne_points" / "timestamps.txt"
        self.labels_dir = self.dir / "velodyne_points" / "labels"  # KITTI-360 has no per-scan labels
        self.poses_dir = self.root / POSES_DIR / drive
        self.cam0_file = self.poses_dir / "cam0_to_world.txt"
        self.imu_poses_file = self.poses_dir / "poses.txt"
        self.calib_file = self.root / CALIB_DIR / "calib_cam_to_velo.txt"
        self.cam_to_pose_file = self.root / CALIB_DIR / "calib_cam_to_pose.txt"
        self.perspective_file = self.root / CALIB_DIR / "perspective.txt"

    def __repr__(self) -> str:
        return f"Kitti360Sequence({str(self.root)!r}, {self.drive!r})"

    @property
    def poses_file(self) -> Path:
        """The ground-truth file used: ``cam0_to_world.txt`` when present, else ``poses.txt``."""
        return self.cam0_file if self.cam0_file.is_file() else self.imu_poses_file

    @property
    def has_poses(self) -> bool:
        """True when ``cam0_to_world.txt`` or ``poses.txt`` exists."""
        return self.poses_file.is_file()

    @functools.cached_property
    def R_rect(self) -> np.ndarray:
        """Rectifying rotation of camera 0 (4x4, unrectified → rectified camera-0): ``perspective.txt``'s
        ``R_rect_00``, identity without the file."""
        if not self.perspective_file.is_file():
            return np.eye(4)
        R = np.eye(4)
        R[:3, :3] = read_keyed(self.perspective_file, "R_rect_00", 9).reshape(3, 3)
        _check_rigid(R, self.perspective_file, None, "R_rect_00")
        return R

    @functools.cached_property
    def cam_to_velo(self) -> np.ndarray:
        """Unrectified camera 0 → velodyne (4x4), ``calib_cam_to_velo.txt``."""
        return read_rigid(self.calib_file)

    @functools.cached_property
    def cam_to_pose(self) -> np.ndarray:
        """Unrectified camera 0 → IMU/GPS pose frame (4x4), ``calib_cam_to_pose.txt``'s ``image_00``."""
        M = np.eye(4)
        M[:3, :] = read_keyed(self.cam_to_pose_file, "image_00", 12, check_all=True).reshape(3, 4)
        _check_rigid(M, self.cam_to_pose_file, None, "image_00")
        return M

    @functools.cached_property
    def Tr(self) -> np.ndarray:
        """Velodyne → (rectified) camera-0 extrinsic (4x4): ``R_rect · calib_cam_to_velo⁻¹``."""
        return self.R_rect @ np.linalg.inv(self.cam_to_velo)

    @functools.cached_property
    def ground_truth(self) -> Trajectory:
        """Camera-0 poses ``P_i`` (rectified camera-0 of frame i → KITTI-360 world, metres) of the posed
        frames, sparse: ``cam0_to_world.txt`` as is, else ``poses_i · cam_to_pose · R_rect⁻¹`` (``poses.txt``)."""
        if not self.has_poses:
            raise InputError(f"sequence {self.id} has no ground truth (neither cam0_to_world.txt nor poses.txt)",
                             self.poses_dir)
        if self.poses_file == self.cam0_file:
            return read_indexed_poses(self.cam0_file, 4)
        imu = read_indexed_poses(self.imu_poses_file, 3)
        return Trajectory(imu.poses @ self.cam_to_pose @ np.linalg.inv(self.R_rect), imu.frames)

    @functools.cached_property
    def all_scan_frames(self) -> np.ndarray:
        """Sorted frame ids of every scan file ``NNNNNNNNNN.bin`` (may be sparse or empty)."""
        if not self.velodyne_dir.is_dir():
            return np.zeros(0, dtype=np.int64)
        ids = [int(m.group(1)) for name in os.listdir(self.velodyne_dir) if (m := _SCAN_NAME.match(name))]
        return np.array(sorted(ids), dtype=np.int64)

    @functools.cached_property
    def scan_frames(self) -> np.ndarray:
        """The frames to run: the scans that have a ground-truth pose (every scan without ground truth).

        Scans without a pose are left out, so that the frames around them are a gap (nothing is
        registered across it); :attr:`unposed_scan_frames` lists them.
        """
        scans = self.all_scan_frames
        if not self.has_poses or not len(scans):
            return scans
        posed = scans[np.isin(scans, self.ground_truth.frames)]
        if not len(posed):
            gt = self.ground_truth.frames
            raise InputError(f"none of the {len(scans)} scans (frames {scans[0]}–{scans[-1]}) has a pose (the poses "
                             f"have frames {gt[0]}–{gt[-1]})", self.poses_file)
        return posed

    @property
    def unposed_scan_frames(self) -> np.ndarray:
        """Frames with a scan but no ground-truth pose (not run: gaps)."""
        return np.setdiff1d(self.all_scan_frames, self.scan_frames)

    def __len__(self) -> int:
        """Frames 0 through the last frame with a scan or a pose."""
        last = int(self.all_scan_frames[-1]) if len(self.all_scan_frames) else -1
        if self.has_poses:
            last = max(last, int(self.ground_truth.frames[-1]))
        return last + 1

    def line_frames(self, lines: int) -> np.ndarray:
        """The frames a per-line file of ``lines`` lines describes: the scans run, in order, when it has one
        line per scan run, else frames 0..lines-1 (line i: frame i)."""
        if lines == len(self.scan_frames):
            return self.scan_frames
        return np.arange(lines, dtype=np.int64)

    def scan_file(self, frame: int) -> Path:
        return self.velodyne_dir / f"{int(frame):010d}.bin"

    @functools.cached_property
    def times(self) -> np.ndarray:
        """Times in seconds since the first line of ``timestamps.txt``, indexed by frame id (line i: frame i;
        NaN past its end), or 0.1 s per frame id without the file."""
        if not self.times_file.is_file():
            return np.arange(len(self)) * 0.1
        times = read_datetimes(self.times_file)
        scans = self.all_scan_frames
        if len(scans) and len(times) <= scans[-1]:
            raise InputError(f"{len(times)} timestamps, but there is a scan of frame {int(scans[-1])} "
                             "(line i is frame i)", self.times_file)
        if len(times) < len(self):
            times = np.concatenate([times, np.full(len(self) - len(times), np.nan)])
        return times

    def timed_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """``(frames, times)`` of the scans run: what a TUM trajectory's stamps are matched to."""
        return self.scan_frames, self.times[self.scan_frames]


class Kitti360Dataset:
    """``kitti360:ROOT``: a KITTI-360 root holding ``data_3d_raw/``, ``data_poses/`` and ``calibration/``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError("a file, not a KITTI-360 root" if self.root.exists() else "dataset folder not found",
                             self.root)
        if not (self.root / RAW_DIR).is_dir() and not (self.root / POSES_DIR).is_dir():
            raise InputError(f"not a KITTI-360 root (no {RAW_DIR}/ or {POSES_DIR}/ inside)", self.root)
        self.drives: dict[str, str] = {}
        """Drive number (``0000``) → drive folder name (``2013_05_28_drive_0000_sync``)."""
        for sub in (RAW_DIR, POSES_DIR):
            folder = self.root / sub
            if not folder.is_dir():
                continue
            for p in sorted(folder.iterdir()):
                m = DRIVE_NAME.match(p.name)
                if not (m and p.is_dir()):
                    continue
                known = self.drives.setdefault(m.group(2), p.name)
                if known != p.name:
                    raise InputError(f"two folders of drive {m.group(2)}: {known} and {p.name}", folder)

    def __repr__(self) -> str:
        return f"Kitti360Dataset({str(self.root)!r})"

    def sequence_ids(self) -> list[str]:
        """The 4-digit numbers of the drives with a scan folder or a pose folder, sorted."""
        return sorted(self.drives)

    def sequence(self, sequence_id: str | int) -> Kitti360Sequence:
        """One drive, by number (``0000``, ``0``, ``00``) or folder name; an error if it is not in the root."""
        number = drive_number(sequence_id)
        if number not in self.drives:
            have = ", ".join(self.sequence_ids()) or "none"
            raise InputError(f"drive {number} not found (no {RAW_DIR}/ or {POSES_DIR}/ folder *_drive_{number}_sync; "
                             f"drives here: {have})", self.root)
        return Kitti360Sequence(self.root, self.drives[number])

    def __getitem__(self, sequence_id: str | int) -> Kitti360Sequence:
        return self.sequence(sequence_id)

    def select(self, specs: list[str] | str | None) -> list[str]:
        """Drive numbers of ``--sequences``: every drive when empty; single ids must exist; a range
        (``00-10``, ``0000-0010``) takes the drives present within it (at least one)."""
        if not specs:
            if not self.drives:
                raise InputError(f"no drive folder (*_drive_DDDD_sync) in {RAW_DIR}/ or {POSES_DIR}/", self.root)
            return self.sequence_ids()
        specs = [specs] if isinstance(specs, str) else list(specs)
        out: list[str] = []
        for spec in specs:
            for part in str(spec).replace(",", " ").split():
                m = _ID.fullmatch(part)
                if m and m.group(2) is not None:
                    lo, hi = int(m.group(1)), int(m.group(2))
                    if hi < lo:
                        raise InputError(f"invalid sequence range {part!r}")
                    found = [d for d in self.sequence_ids() if lo <= int(d) <= hi]
                    if not found:
                        raise InputError(f"no drive in {part} (drives here: {', '.join(self.sequence_ids()) or 'none'})",
                                         self.root)
                else:
                    found = [self.sequence(part).id]
                out += [d for d in found if d not in out]
        if not out:
            raise InputError("no sequence given")
        return out
