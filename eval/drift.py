"""KITTI drift: the official odometry devkit's segment errors, vectorized.

For every start frame (every ``step`` frames) and every segment length, the end frame is the
first frame whose distance along the ground-truth path exceeds start + length; the segment
error is ``E = (P̂_a⁻¹ P̂_b)⁻¹ (P_a⁻¹ P_b)``. ``t_err = ‖trans(E)‖ / length`` and
``r_err = angle(E) / length``; speed = length / (0.1 s · (b − a + 1)). Inverses are general
matrix inverses, as in the devkit, so results agree with it to rounding on files whose
rotations are stored with few digits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kittiodom.transforms import rotation_angle, translation_norm

LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP = 10
SPEEDS: tuple[float, ...] = tuple(float(s) for s in range(2, 25, 2))
MIN_SEGMENTS = 3
"""The devkit plots a length or speed bin only when it holds more than 2.5 segments."""


@dataclass(frozen=True)
class Segments:
    """All devkit segments of one sequence (one entry per segment)."""

    first_frame: np.ndarray
    length: np.ndarray
    """Segment length in metres along the ground-truth path."""
    speed: np.ndarray
    """m/s, assuming 10 Hz."""
    t_err: np.ndarray
    """Translation error per metre (fraction, ×100 for %)."""
    r_err: np.ndarray
    """Rotation error in radians per metre."""

    def __len__(self) -> int:
        return len(self.length)

    @property
    def t_rel_pct(self) -> float:
        """Mean translational drift in percent (nan without segments)."""
        return float(np.mean(self.t_err) * 100.0) if len(self) else float("nan")

    @property
    def r_rel_deg_per_100m(self) -> float:
        """Mean rotational drift in degrees per 100 m (nan without segments)."""
        return float(np.degrees(np.mean(self.r_err)) * 100.0) if len(self) else float("nan")

    def by_length(self, lengths: tuple[float, ...] = LENGTHS) -> list[tuple[float, float, float, int]]:
        """Devkit per-length curve: ``(length_m, t_rel_pct, r_rel_deg_per_100m, segments)``."""
        return self._binned(self.length, lengths, 1.0)

    def by_speed(self, speeds: tuple[float, ...] = SPEEDS) -> list[tuple[float, float, float, int]]:
        """Devkit per-speed curve (bins ±2 m/s around 2, 4, … 24 m/s)."""
        return self._binned(self.speed, speeds, 2.0)

    def _binned(self, values: np.ndarray, centres: tuple[float, ...], half: float):
        out = []
        for c in centres:
            m = np.abs(values - c) < half
            n = int(m.sum())
            if n >= MIN_SEGMENTS:
                out.append((c, float(self.t_err[m].mean() * 100), float(np.degrees(self.r_err[m].mean()) * 100), n))
        return out


def pool(parts: list[Segments]) -> Segments:
    """The segments of several sequences as one set; its ``t_rel_pct`` / ``r_rel_deg_per_100m``
    are the devkit's pooled means over all segments (longer sequences weigh more)."""
    fields = ("first_frame", "length", "speed", "t_err", "r_err")
    if not parts:
        return Segments(*(np.zeros(0) for _ in fields))
    cls = type(parts[0])  # float32 segments (kittiodom.eval.devkit32) pool with float32 sums
    return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in fields))


def path_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative distance in metres along the positions of (N, 4, 4) poses (first is 0)."""
    steps = np.sqrt((np.diff(poses[:, :3, 3], axis=0) ** 2).sum(axis=1))
    return np.concatenate([[0.0], np.cumsum(steps)])


def segment_ends(
    dist: np.ndarray, lengths: tuple[float, ...], step: int, available: np.ndarray | None, dtype: type
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First frames, last frames and lengths (m, in ``dtype``) of the devkit's segments.

    A segment starts every ``step`` frames and ends at the first frame whose path distance
    ``dist`` exceeds its start's by the length; it counts when that frame exists and, with
    ``available``, when both its ends have an estimate.
    """
    n = len(dist)
    firsts = np.arange(0, n, step)
    L = np.asarray(lengths, dtype=dtype)
    first = np.repeat(firsts, len(L))
    length = np.tile(L, len(firsts))
    last = np.searchsorted(dist, dist[first] + length, side="right")
    ok = last < n
    if available is not None:
        ok &= available[first] & available[np.minimum(last, n - 1)]
    return first[ok], last[ok], length[ok]


def segment_error_motions(
    gt: np.ndarray, est: np.ndarray, first: np.ndarray, last: np.ndarray,
    inv_gt: np.ndarray | None = None, inv_est: np.ndarray | None = None,
) -> np.ndarray:
    """The devkit's error motion of each segment, ``(est_first⁻¹ est_last)⁻¹ (gt_first⁻¹ gt_last)``,
    computed as the devkit orders its products (``inv_*`` are the poses' inverses, if known)."""
    if inv_gt is None:
        inv_gt = np.linalg.inv(gt)
    if inv_est is None:
        inv_est = np.linalg.inv(est)
    delta_gt = inv_gt[first] @ gt[last]
    return (inv_est[last] @ est[first]) @ delta_gt


def segment_errors(
    gt: np.ndarray,
    est: np.ndarray,
    available: np.ndarray | None = None,
    lengths: tuple[float, ...] = LENGTHS,
    step: int = STEP,
    inv_gt: np.ndarray | None = None,
    inv_est: np.ndarray | None = None,
) -> Segments:
    """Devkit segment errors of estimated poses ``est`` against ground truth ``gt`` (N, 4, 4).

    ``available`` marks the frames that have an estimate (all by default): a segment counts
    only when both its ends have one, as in the kitti-odom-eval toolbox for sparse results.
    """
    first, last, length = segment_ends(path_distances(gt), lengths, step, available, np.float64)
    E = segment_error_motions(gt, est, first, last, inv_gt, inv_est)
    t_err = translation_norm(E) / length
    r_err = rotation_angle(E) / length
    speed = length / (0.1 * (last - first + 1))
    return Segments(first, length, speed, t_err, r_err)
