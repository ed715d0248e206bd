"""Reading and writing the KITTI odometry file formats.

- pose files: one pose a line, 12 floats (row-major 3x4), or 13 with a leading frame index;
- ``calib.txt``: ``Key: v1 v2 …`` lines, ``Tr`` maps velodyne into camera-0 coordinates;
- ``times.txt``: one timestamp in seconds a line;
- velodyne scans: little-endian float32 records ``x y z reflectance`` (16 bytes a point,
  velodyne frame, metres);
- SemanticKITTI labels: one uint32 a point, the lower 16 bits the class id.

Errors name the file and, for text files, the line.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from kittiodom.atomic import atomic_path, write_text
from kittiodom.errors import InputError
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import RIGID_TOLERANCE, rigidity_error

SCAN_DTYPE = np.dtype("<f4")
POINT_BYTES = 16


def _parse_rows(path: Path, text: str, widths: tuple[int, ...], what: str) -> tuple[np.ndarray, int]:
    """Parse whitespace-separated numeric rows that all have one of ``widths`` columns."""
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputError(f"empty {what} file", path)
    counts = [len(line.split()) for line in lines]
    width = counts[0]
    if width not in widths:
        tum_like = what == "pose" and (lines[0].lstrip().startswith("#") or width == 8)
        hint = " (a TUM trajectory, timestamp tx ty tz qx qy qz qw? evaluate reads it with --format tum)" if tum_like else ""
        raise InputError(f"expected {' or '.join(map(str, widths))} values, found {width}{hint}", path, 1)
    for number, count in enumerate(counts, start=1):
        if count != width:
            raise InputError(f"expected {width} values like line 1, found {count}", path, number)
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        for number, line in enumerate(lines, start=1):
            for token in line.split():
                try:
                    float(token)
                except ValueError:
                    raise InputError(f"not a number: {token!r}", path, number) from None
        raise
    rows = values.reshape(len(lines), width)
    bad = ~np.isfinite(rows).all(axis=1)
    if bad.any():
        raise InputError("NaN or infinite value", path, int(np.argmax(bad)) + 1)
    return rows, width


def read_text(path: Path, what: str) -> str:
    """The text of a ``what`` file (a byte-order mark dropped); a one-line :class:`InputError` when it is
    missing, a folder or unreadable."""
    try:
        return path.read_text(encoding="utf-8-sig")  # a byte-order mark (some Windows editors write one) is not data
    except FileNotFoundError:
        raise InputError(f"{what} file not found", path) from None
    except IsADirectoryError:
        raise InputError(f"{what} path is a folder, not a file", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {what} file ({exc.__class__.__name__}: {exc})", path) from None


def _file_size(path: Path, what: str) -> int:
    try:
        st = path.stat()
    except FileNotFoundError:
        raise InputError(f"{what} file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read {what} file ({exc})", path) from None
    if not path.is_file():
        raise InputError(f"{what} path is not a regular file", path)
    return st.st_size


def read_poses(path: str | os.PathLike, check_rigid: bool = True) -> Trajectory:
    """Read a KITTI pose file into a :class:`Trajectory` (poses as 4x4 float64).

    13-column lines carry the frame index first; 12-column files hold frames 0..N-1.
    With ``check_rigid`` a rotation block that is not orthonormal (or has det <= 0) is an error.
    """
    path = Path(path)
    text = read_text(path, "pose")
    rows, width = _parse_rows(path, text, (12, 13), "pose")
    if width == 13:
        frames_f = rows[:, 0]
        if np.any(frames_f != np.round(frames_f)) or np.any(frames_f < 0):
            line = int(np.argmax((frames_f != np.round(frames_f)) | (frames_f < 0))) + 1
            raise InputError("frame index is not a non-negative integer", path, line)
        frames = frames_f.astype(np.int64)
        if len(frames) > 1 and np.any(np.diff(frames) <= 0):
            line = int(np.argmax(np.diff(frames) <= 0)) + 2
            raise InputError("frame indices must increase strictly", path, line)
        rows = rows[:, 1:]
    else:
        frames = np.arange(len(rows), dtype=np.int64)
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    if check_rigid:
        err = rigidity_error(poses)
        bad = err >= RIGID_TOLERANCE
        if bad.any():
            i = int(np.argmax(bad))
            raise InputError(
                f"rotation is not rigid (|RᵀR − I| = {err[i]:.3g}, det = {np.linalg.det(poses[i, :3, :3]):.4g})",
                path,
                i + 1,
            )
    return Trajectory(poses, frames)


def format_poses(poses: np.ndarray, frames: np.ndarray | None = None) -> str:
    """KITTI pose text for (N, 4, 4) poses; with ``frames``, 13 columns (index first)."""
    rows = np.asarray(poses, dtype=np.float64)[:, :3, :].reshape(-1, 12)
    body = [" ".join(f"{v:.12e}" for v in row) for row in rows]
    if frames is not None:
        body = [f"{int(f)} {line}" for f, line in zip(frames, body, strict=True)]
    return "\n".join(body) + "\n"


def write_poses(path: str | os.PathLike, poses: np.ndarray | Trajectory, with_index: bool | None = None) -> None:
    """Write poses in KITTI format, atomically.

    A :class:`Trajectory` that is not dense (frames other than 0..N-1) is written with 13
    columns so that its frame indices survive; ``with_index`` forces either form.
    """
    if isinstance(poses, Trajectory):
        frames = poses.frames
        if with_index is None:
            with_index = not poses.is_dense
        poses = poses.poses
    else:
        frames = np.arange(len(poses))
    write_text(path, format_poses(poses, frames if with_index else None))


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read ``calib.txt`` into ``{key: matrix}``; 12-value entries become 4x4 matrices."""
    path = Path(path)
    lines = read_text(path, "calibration").splitlines()
    out: dict[str, np.ndarray] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise InputError("expected 'Key: values'", path, number)
        try:
            values = np.array(rest.split(), dtype=np.float64)
        except ValueError:
            raise InputError(f"non-numeric value in {key.strip()}", path, number) from None
        if not np.isfinite(values).all():
            raise InputError(f"NaN or infinite value in {key.strip()}", path, number)
        if values.size == 12:
            M = np.eye(4)
            M[:3, :] = values.reshape(3, 4)
            out[key.strip()] = M
        else:
            out[key.strip()] = values
    return out


def read_tr(path: str | os.PathLike) -> np.ndarray:
    """The 4x4 velodyne → camera-0 extrinsic ``Tr`` of a ``calib.txt``."""
    calib = read_calib(path)
    if "Tr" not in calib or np.shape(calib["Tr"]) != (4, 4):
        raise InputError("no 12-value 'Tr:' line", path)
    Tr = calib["Tr"]
    if rigidity_error(Tr) >= RIGID_TOLERANCE:
        raise InputError("'Tr' is not a rigid transform", path)
    return Tr


def format_calib(Tr: np.ndarray, extra: dict[str, np.ndarray] | None = None) -> str:
    """``calib.txt`` text holding ``extra`` entries (e.g. P0..P3) and ``Tr``."""
    entries = dict(extra or {})
    entries["Tr"] = Tr
    lines = []
    for key, M in entries.items():
        M = np.asarray(M, dtype=np.float64)
        values = M[:3, :].ravel() if M.shape == (4, 4) else M.ravel()
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in values))
    return "\n".join(lines) + "\n"


def write_calib(path: str | os.PathLike, Tr: np.ndarray, extra: dict | None = None) -> None:
    """Write a ``calib.txt`` atomically."""
    write_text(path, format_calib(Tr, extra))


def read_times(path: str | os.PathLike) -> np.ndarray:
    """Timestamps in seconds from ``times.txt``."""
    path = Path(path)
    text = read_text(path, "times")
    rows, _ = _parse_rows(path, text, (1,), "times")
    return rows[:, 0]


def write_times(path: str | os.PathLike, times: np.ndarray) -> None:
    """Write ``times.txt`` atomically (``%e`` like KITTI's own files)."""
    write_text(path, "".join(f"{t:e}\n" for t in np.asarray(times, dtype=np.float64)))


def read_scan(path: str | os.PathLike, mmap: bool = False) -> np.ndarray:
    """Read a velodyne ``.bin`` as an (N, 4) float32 array ``x y z reflectance``.

    With ``mmap`` the array is a read-only memory map (pages load on first touch).
    A size that is not a multiple of 16 bytes is an error: the file is corrupt.
    """
    path = Path(path)
    size = _file_size(path, "scan")
    if size % POINT_BYTES:
        raise InputError(f"corrupt scan: {size} bytes is not a multiple of {POINT_BYTES} (x y z r float32)", path)
    if size == 0:
        return np.zeros((0, 4), dtype=np.float32)
    try:
        if mmap:
            return np.memmap(path, dtype=SCAN_DTYPE, mode="r").reshape(-1, 4)
        return np.fromfile(path, dtype=SCAN_DTYPE).reshape(-1, 4)
    except OSError as exc:
        raise InputError(f"cannot read scan ({exc})", path) from None


def check_scan(points: np.ndarray, path: str | os.PathLike) -> np.ndarray:
    """``points`` if they are a usable scan; an :class:`InputError` naming ``path`` if the scan is
    empty or has a point with a non-finite coordinate (NaN, ±inf), which no estimator or sampler
    may silently pass on."""
    if len(points) == 0:
        raise InputError("empty scan: it holds no point", path)
    finite = np.isfinite(points[:, :3]).all(axis=1)
    if not finite.all():
        bad = int(len(finite) - finite.sum())
        raise InputError(f"scan has {bad} of {len(points)} points with non-finite coordinates (NaN or inf)", path)
    return points


def write_scan(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write (N, 4) points as a velodyne ``.bin`` (float32 little-endian), atomically."""
    points = np.ascontiguousarray(points, dtype=SCAN_DTYPE)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"scan must be (N, 4), got {points.shape}")
    with atomic_path(path) as tmp:
        points.tofile(tmp)


def read_label(path: str | os.PathLike) -> np.ndarray:
    """Read a SemanticKITTI ``.label`` file: (N,) uint32, class id in the lower 16 bits."""
    path = Path(path)
    size = _file_size(path, "label")
    if size % 4:
        raise InputError(f"corrupt label file: {size} bytes is not a multiple of 4", path)
    try:
        return np.fromfile(path, dtype="<u4")
    except OSError as exc:
        raise InputError(f"cannot read label file ({exc})", path) from None


def write_label(path: str | os.PathLike, labels: np.ndarray) -> None:
    """Write (N,) uint32 SemanticKITTI labels atomically."""
    with atomic_path(path) as tmp:
        np.ascontiguousarray(labels, dtype="<u4").tofile(tmp)
