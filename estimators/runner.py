"""Running an estimator over a sequence's scans.

The runner feeds frames in order to :meth:`Estimator.step`, times each step, checks the
``transformation`` of every returned :class:`~kittiodom.estimators.base.Registration`,
integrates the frame-to-frame transforms ``T_{i,i+1}`` (velodyne frame) into LiDAR poses ``Q_i``
and converts them to camera-0 poses ``P_i = Tr · Q_i · Tr⁻¹``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from kittiodom.dataset import Sequence
from kittiodom.errors import KittiodomError, clean_message, interrupted
from kittiodom.estimators.base import Estimator, Frame, Registration, TrajectorySource
from kittiodom.labels import integrate, lidar_to_camera
from kittiodom.progress import progress
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import is_rigid


class EstimatorFailure(KittiodomError):
    """An estimator raised, or returned a non-finite or non-rigid transform."""


@dataclass
class RunResult:
    """What one estimator produced on one sequence."""

    sequence: str
    trajectory: Trajectory
    """Camera-0 poses ``P̂_i`` (``P̂_0 = I`` at the first processed frame)."""
    step_seconds: np.ndarray | None = None
    """Seconds spent in the estimator per frame (preprocessing included, scan loading excluded), with
    the :attr:`~kittiodom.estimators.base.Registration.reused_seconds` of work handed over by another."""
    load_seconds: np.ndarray | None = None
    failures: list[dict] = field(default_factory=list)
    """``{"frame": i, "stage": "load" | "estimate", "error": "..."}`` per affected frame."""
    gaps: list[dict] = field(default_factory=list)
    """``{"after": i, "frame": j}`` where the scans skip frames: the pair (i, j) is never registered and
    the estimator restarts at j. The trajectory bridges the gap by repeating the last motion ``j − i``
    times (so that it stays one file); scores treat each unbroken piece on its own
    (:func:`kittiodom.eval.metrics.evaluate_sequence` ``breaks``)."""


def check_transform(T: object) -> np.ndarray:
    """``T`` as a 4x4 float64 array; ``ValueError`` unless it is finite and rigid."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"returned an array of shape {T.shape}, not 4x4")
    if not np.isfinite(T).all():
        raise ValueError("returned a non-finite transform")
    if not bool(is_rigid(T)):
        raise ValueError("returned a non-rigid transform")
    return T


def check_poses(Q: object) -> np.ndarray:
    """``Q`` as (n, 4, 4) float64; ``ValueError`` unless every pose is finite and rigid."""
    Q = np.asarray(Q, dtype=np.float64)
    if Q.ndim != 3 or Q.shape[1:] != (4, 4):
        raise ValueError(f"finish() returned an array of shape {Q.shape}, not (n, 4, 4)")
    for T in Q:
        check_transform(T)
    return Q


def run_sequence(
    estimator: Estimator,
    sequence: Sequence,
    frames: np.ndarray | None = None,
    keep_going: bool = False,
    show_progress: bool = True,
) -> RunResult:
    """Run ``estimator`` over ``frames`` (default: every scan of ``sequence``) in order.

    Only an :class:`~kittiodom.estimators.base.Estimator` runs; a trajectory source gives its
    trajectory directly (``source.trajectory(sequence)``).

    A Ctrl-C (also one a library turned into its own error) raises ``KeyboardInterrupt`` and an
    ``ImportError`` propagates as it is, with or without ``keep_going``: neither is a frame's failure.
    Without ``keep_going`` the first failure raises :class:`EstimatorFailure` (or the scan's
    :class:`~kittiodom.errors.InputError`) naming the frame. With it, a failed frame is
    recorded and its motion is taken as the previous one (constant velocity); after a scan that
    cannot be loaded the estimator is reset, so the pair after it is filled the same way.
    Scans that are not neighbours (a sparse folder) are never registered to each other: see
    :attr:`RunResult.gaps`. After the last frame :meth:`Estimator.finish` may return revised poses
    of every frame (kiss-slam's loop closures); they replace the integrated steps when the run had
    no gap and no failure (the estimator saw the whole run as one sequence).
    """
    if isinstance(estimator, TrajectorySource):
        raise TypeError(f"{estimator.name!r} is a trajectory source: read it with .trajectory(sequence), not run_sequence")
    frames = sequence.scan_frames if frames is None else np.asarray(frames, dtype=np.int64)
    if len(frames) == 0:
        raise KittiodomError(f"sequence {sequence.id} has no scans in {sequence.velodyne_dir}")
    if len(frames) < estimator.min_frames:
        raise KittiodomError(f"sequence {sequence.id} has {len(frames)} frames to run, fewer than the "
                             f"{estimator.min_frames} that estimator {estimator.name!r} needs (its window)")
    times = sequence.times if sequence.times_file.is_file() else None
    estimator.reset()
    steps: list[np.ndarray] = []
    step_s = np.zeros(len(frames))
    load_s = np.zeros(len(frames))
    failures: list[dict] = []
    last = np.eye(4)
    bar = progress(frames, desc=f"{estimator.name} {sequence.id}", unit="scan") if show_progress else frames
    gaps: list[dict] = []
    for k, frame in enumerate(bar):
        frame = int(frame)
        gap = k > 0 and frame != int(frames[k - 1]) + 1
        if gap:  # never register scans that are not neighbours (sparse folders)
            estimator.reset()
        t0 = time.perf_counter()
        try:
            points = sequence.scan(frame)
        except KittiodomError as exc:
            if not keep_going:
                raise
            failures.append({"frame": frame, "stage": "load", "error": str(exc)})
            estimator.reset()
            if k > 0:
                steps.append(last)
            continue
        t1 = time.perf_counter()
        stamp = float(times[frame]) if times is not None and frame < len(times) else 0.1 * frame
        reused = 0.0  # seconds of work another estimator did for this frame (Registration.reused_seconds)
        try:
            registration = estimator.step(Frame(frame, points, stamp))
            T = None
            if registration is not None:
                if not isinstance(registration, Registration):
                    raise TypeError(f"step() returned {type(registration).__name__}, not a Registration or None")
                T = check_transform(registration.transformation)
                reused = registration.reused_seconds
        except Exception as exc:  # an estimator's bug or numeric failure must name the frame
            if interrupted(exc):  # a Ctrl-C that a library turned into its own error: the run stops
                raise KeyboardInterrupt from None
            if isinstance(exc, ImportError):  # a missing or broken package fails every frame alike: not a frame's
                raise
            error = clean_message(str(exc))
            message = f"estimator {estimator.name!r} failed on sequence {sequence.id} frame {frame}: {error}"
            if not keep_going:
                raise EstimatorFailure(message) from exc
            failures.append({"frame": frame, "stage": "estimate", "error": error})
            T = last if k > 0 else None
        t2 = time.perf_counter()
        load_s[k], step_s[k] = t1 - t0, t2 - t1 + reused
        if k == 0:
            continue
        if T is None and gap:
            skipped = frame - int(frames[k - 1])
            gaps.append({"after": int(frames[k - 1]), "frame": frame})
            T = np.linalg.matrix_power(last, skipped)
        elif T is None:  # first frame after a reset
            failures.append({"frame": frame, "stage": "estimate", "error": "no motion after reset"})
            T = last
        steps.append(T)
        last = T
    Q = integrate(np.array(steps).reshape(-1, 4, 4))
    t0 = time.perf_counter()
    revised = estimator.finish()  # a pipeline that revises its past (loop closures) replaces the steps
    step_s[-1] += time.perf_counter() - t0
    if revised is not None and not failures and not gaps and len(revised) == len(Q):
        Q = check_poses(revised)
    P = lidar_to_camera(Q, sequence.Tr)
    return RunResult(sequence.id, Trajectory(P, frames), step_s, load_s, failures, gaps)
