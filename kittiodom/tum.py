"""TUM trajectories (``timestamp tx ty tz qx qy qz qw``, as read and written by evo and KISS-ICP).

- one pose a line: time in seconds, position in metres, unit quaternion ``qx qy qz qw``
  (scalar last) of the rotation that maps the pose's frame into the world frame;
- lines starting with ``#`` and blank lines are ignored; lines may come in any order (they are
  sorted by time), but a timestamp may not repeat;
- kittiodom reads and writes them in the same frame as its KITTI files (camera-0 for KITTI
  sequences, the scan frame for scan folders).

A TUM file carries times, not frame numbers: :func:`associate` gives each pose the frame whose
time (``times.txt``) is nearest, within a tolerance. Errors name the file and the line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kittiodom.atomic import write_text
from kittiodom.errors import InputError
from kittiodom.trajectory import Trajectory

COLUMNS = 8
QUATERNION_TOLERANCE = 1e-3
"""A quaternion whose norm is further than this from 1 is an error (a smaller deviation, from
rounding in the file, is normalised away)."""
DEFAULT_MAX_TIME_DIFF = 0.01
"""Seconds: the default association tolerance (evo's ``t_max_diff``); KITTI scans are ~0.104 s apart."""
MIN_MATCHED_SHARE = 0.5
"""Fewer matched poses than this share of a file's poses (or fewer than two) is an error."""


@dataclass(frozen=True)
class TumTrajectory:
    """Poses (N, 4, 4) float64 sorted by their timestamps (N,) in seconds."""

    times: np.ndarray
    poses: np.ndarray
    lines: np.ndarray
    """The 1-based line of the file each pose came from."""


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError("TUM trajectory file not found", path) from None
    except IsADirectoryError:
        raise InputError("TUM trajectory path is a folder, not a file", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read TUM trajectory file ({exc.__class__.__name__}: {exc})", path) from None


def read_tum(path: str | os.PathLike) -> TumTrajectory:
    """Read a TUM trajectory file (sorted by time on return)."""
    path = Path(path)
    numbers: list[int] = []
    rows: list[list[str]] = []
    for number, line in enumerate(_read_text(path).splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        values = text.replace(",", " ").split()
        if len(values) != COLUMNS:
            raise InputError(f"expected {COLUMNS} values (timestamp tx ty tz qx qy qz qw), found {len(values)}", path, number)
        numbers.append(number)
        rows.append(values)
    if not rows:
        raise InputError("empty TUM trajectory file", path)
    try:
        data = np.array(rows, dtype=np.float64)
    except ValueError:
        for number, values in zip(numbers, rows, strict=True):
            for token in values:
                try:
                    float(token)
                except ValueError:
                    raise InputError(f"not a number: {token!r}", path, number) from None
        raise
    lines = np.array(numbers, dtype=np.int64)
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise InputError("NaN or infinite value", path, int(lines[np.argmax(bad)]))
    norm = np.linalg.norm(data[:, 4:8], axis=1)
    bad = np.abs(norm - 1.0) > QUATERNION_TOLERANCE
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"quaternion qx qy qz qw is not a unit quaternion (norm {norm[i]:.6g})", path, int(lines[i]))
    order = np.argsort(data[:, 0], kind="stable")
    data, lines = data[order], lines[order]
    same = np.diff(data[:, 0]) == 0
    if same.any():
        i = int(np.argmax(same))
        raise InputError(f"timestamp {data[i + 1, 0]!r} repeats (also on line {lines[i]})", path, int(lines[i + 1]))
    return TumTrajectory(data[:, 0], to_poses(data[:, 1:4], data[:, 4:8] / norm[order, None]), lines)


def to_poses(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from (N, 3) positions and (N, 4) unit quaternions ``qx qy qz qw``."""
    from scipy.spatial.transform import Rotation

    poses = np.zeros((len(positions), 4, 4))
    poses[:, :3, :3] = Rotation.from_quat(quaternions).as_matrix()
    poses[:, :3, 3] = positions
    poses[:, 3, 3] = 1.0
    return poses


def to_quaternions(poses: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions ``qx qy qz qw`` of the rotations of (N, 4, 4) poses.

    Rotation blocks that are not exactly orthonormal (KITTI files store 6 to 9 digits) are
    projected onto the nearest rotation first, so the quaternion is that rotation's.
    """
    from scipy.spatial.transform import Rotation

    U, _, Vt = np.linalg.svd(np.asarray(poses, dtype=np.float64)[:, :3, :3])
    return Rotation.from_matrix(U @ Vt).as_quat()


def format_tum(times: np.ndarray, poses: np.ndarray) -> str:
    """TUM text for (N, 4, 4) poses at ``times`` (seconds); 17 significant digits, lossless."""
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    rows = np.column_stack([times, poses[:, :3, 3], to_quaternions(poses)])
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in rows)


def write_tum(path: str | os.PathLike, times: np.ndarray, poses: np.ndarray) -> None:
    """Write a TUM trajectory file atomically."""
    if len(times) != len(poses):
        raise ValueError("one timestamp per pose")
    write_text(path, "# timestamp tx ty tz qx qy qz qw\n" + format_tum(times, poses))


def associate(stamps: np.ndarray, times: np.ndarray, max_diff: float) -> np.ndarray:
    """For each of the sorted ``stamps``, the index of the nearest of the sorted ``times``, or -1.

    A stamp matches when the nearest time is at most ``max_diff`` seconds away; when several
    stamps pick the same time, only the closest keeps it (the others get -1).
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if not len(times) or not len(stamps):
        return np.full(len(stamps), -1, dtype=np.int64)
    right = np.clip(np.searchsorted(times, stamps), 1, len(times) - 1) if len(times) > 1 else np.zeros(len(stamps), int)
    left = np.maximum(right - 1, 0)
    pick = np.where(np.abs(times[left] - stamps) <= np.abs(times[right] - stamps), left, right)
    diff = np.abs(times[pick] - stamps)
    match = np.where(diff <= max_diff, pick, -1)
    # one stamp per time: the closest keeps it (the earlier stamp on a tie)
    cand = np.flatnonzero(match >= 0)
    order = cand[np.lexsort((cand, diff[cand], match[cand]))]
    keep = np.ones(len(order), dtype=bool)
    keep[1:] = match[order[1:]] != match[order[:-1]]
    out = np.full(len(stamps), -1, dtype=np.int64)
    out[order[keep]] = match[order[keep]]
    return out


def to_trajectory(
    tum: TumTrajectory,
    times: np.ndarray,
    max_diff: float = DEFAULT_MAX_TIME_DIFF,
    path: object | None = None,
    min_share: float = MIN_MATCHED_SHARE,
) -> tuple[Trajectory, dict]:
    """The poses of ``tum`` as a :class:`Trajectory` over the frames whose ``times`` they match.

    Returns the trajectory and an association report: ``poses``, ``matched``, ``unmatched`` (how
    many poses had no frame within ``max_diff`` s, or lost it to a closer pose),
    ``unmatched_times`` (the first 20), ``max_time_diff_s`` (the largest difference among the
    matches) and ``tolerance_s``. Fewer than two matches, or fewer than ``min_share`` of the
    poses, is an :class:`InputError` naming ``path``.
    """
    times = np.asarray(times, dtype=np.float64)
    if len(times) > 1 and np.any(np.diff(times) <= 0):
        raise InputError("frame timestamps must increase strictly to associate a TUM trajectory")
    match = associate(tum.times, times, max_diff)
    ok = match >= 0
    n_ok = int(ok.sum())
    report = {
        "poses": int(len(match)),
        "matched": n_ok,
        "unmatched": int(len(match) - n_ok),
        "unmatched_times": [float(t) for t in tum.times[~ok][:20]],
        "max_time_diff_s": float(np.abs(times[match[ok]] - tum.times[ok]).max()) if n_ok else None,
        "tolerance_s": float(max_diff),
    }
    if n_ok < 2 or n_ok < min_share * len(match):
        span = f"{times[0]:.3f}..{times[-1]:.3f} s" if len(times) else "none"
        raise InputError(
            f"only {n_ok} of {len(match)} TUM poses match a frame time within {max_diff:g} s "
            f"(frame times {span}, poses {tum.times[0]:.3f}..{tum.times[-1]:.3f} s): wrong times.txt or tolerance?",
            path,
        )
    frames = match[ok]
    order = np.argsort(frames)
    return Trajectory(tum.poses[ok][order], frames[order]), report
