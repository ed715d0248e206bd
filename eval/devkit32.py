"""KITTI drift in the official devkit binary's float32 arithmetic (``evaluate --devkit float32``).

:mod:`kittiodom.eval.drift` follows the devkit's *definition* in float64. The C++ program behind
the leaderboard (``evaluate_odometry.cpp``) stores path distances, segment lengths, errors and
their sums as ``float``; its matrices (``Matrix``, pose products and inverses) are ``double``.
This module reproduces that arithmetic step by step, vectorized:

- ``trajectoryDistances``: ``dx = float(x_{i-1} − x_i)`` (difference in double, rounded),
  ``dist[i] = dist[i−1] + sqrtf(dx·dx + dy·dy + dz·dz)``, all in float32, accumulated in order;
- ``lastFrameFromSegmentLength``: the first frame with ``dist[i] > dist[first] + len`` in float32,
  so a segment may end one frame earlier or later than with float64 distances;
- ``rotationError``: ``a, b, c`` = float32 diagonal of the (double) error pose,
  ``d = float(0.5 · (double(a + b + c) − 1.0))`` clamped to [−1, 1], then ``acosf(d)``. Near
  ``d = 1`` float32 steps are 6e-8, so small rotation errors are quantised (the main source of
  the r_rel difference to float64);
- ``translationError``: ``sqrtf`` of the float32 squares of the error translation;
- ``r_err / len``, ``t_err / len`` in float32; ``speed = float(len / (0.1 · frames))``;
- means (``saveStats``, ``saveErrorPlots``): float32 sums in segment order divided by the float32
  count.

``acosf`` is taken as ``acos`` in double rounded to float32 (correctly rounded; glibc's
``acosf`` agrees to at most one float32 step per segment, far below the 1e-6 the figures need).
Units as in :mod:`kittiodom.eval.drift`: metres, fractions, radians per metre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kittiodom.eval.drift import LENGTHS, MIN_SEGMENTS, STEP, Segments, segment_ends, segment_error_motions

F32 = np.float32


def float32_sum(values: np.ndarray) -> np.float32:
    """``float s = 0; for (v) s += v;`` — a sequential float32 sum (numpy's ``sum`` is pairwise)."""
    values = np.asarray(values, dtype=F32)
    if not len(values):
        return F32(0.0)
    return np.cumsum(values, dtype=F32)[-1]


def float32_mean(values: np.ndarray) -> float:
    """The devkit's ``sum / num`` in float32 (nan for no values)."""
    if not len(values):
        return float("nan")
    return float(float32_sum(values) / F32(len(values)))


@dataclass(frozen=True)
class Segments32(Segments):
    """Devkit segments whose fields are float32 and whose means are float32 sums, as in the binary."""

    @property
    def t_rel_pct(self) -> float:
        """``saveStats``' t_err (float32) in percent (nan without segments)."""
        return float32_mean(self.t_err) * 100.0 if len(self) else float("nan")

    @property
    def r_rel_deg_per_100m(self) -> float:
        """``saveStats``' r_err (float32, rad/m) in degrees per 100 m (nan without segments)."""
        return float(np.degrees(float32_mean(self.r_err)) * 100.0) if len(self) else float("nan")

    def _binned(self, values: np.ndarray, centres: tuple[float, ...], half: float):
        out = []
        for c in centres:
            m = np.abs(values - F32(c)) < half
            n = int(m.sum())
            if n >= MIN_SEGMENTS:
                out.append((c, float32_mean(self.t_err[m]) * 100.0, float(np.degrees(float32_mean(self.r_err[m])) * 100.0), n))
        return out


def path_distances32(poses: np.ndarray) -> np.ndarray:
    """``trajectoryDistances``: float32 cumulative distance in metres along (N, 4, 4) poses."""
    d = np.diff(poses[:, :3, 3], axis=0).astype(F32)
    steps = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
    return np.cumsum(np.concatenate([np.zeros(1, F32), steps]), dtype=F32)


def rotation_error32(E: np.ndarray) -> np.ndarray:
    """``rotationError`` of (M, 4, 4) double error poses: radians, float32."""
    a, b, c = (E[:, k, k].astype(F32) for k in range(3))
    d = (0.5 * ((a + b + c).astype(np.float64) - 1.0)).astype(F32)
    d = np.clip(d, F32(-1.0), F32(1.0))
    return np.arccos(d.astype(np.float64)).astype(F32)


def translation_error32(E: np.ndarray) -> np.ndarray:
    """``translationError`` of (M, 4, 4) double error poses: metres, float32."""
    dx, dy, dz = (E[:, k, 3].astype(F32) for k in range(3))
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def segment_errors32(
    gt: np.ndarray, est: np.ndarray, available: np.ndarray | None = None, lengths: tuple[float, ...] = LENGTHS,
    step: int = STEP, inv_gt: np.ndarray | None = None, inv_est: np.ndarray | None = None,
    distance_poses: np.ndarray | None = None,
) -> Segments32:
    """:func:`kittiodom.eval.drift.segment_errors` in the binary's float32 arithmetic.

    ``distance_poses`` are the ground-truth poses the path distances are measured on (default
    ``gt``): pass the poses as read from the file to measure exactly what the binary measures
    (re-anchoring moves the float32 rounding of the differences).
    """
    dist = path_distances32(gt if distance_poses is None else distance_poses)
    first, last, length = segment_ends(dist, lengths, step, available, F32)
    E = segment_error_motions(gt, est, first, last, inv_gt, inv_est)
    t_err = translation_error32(E) / length
    r_err = rotation_error32(E) / length
    frames = (last - first + 1).astype(F32)
    speed = (length.astype(np.float64) / (0.1 * frames.astype(np.float64))).astype(F32)
    return Segments32(first, length, speed, t_err, r_err)
