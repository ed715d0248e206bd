"""All metrics of one sequence: KITTI drift, ATE, RTE/RRE.

Inputs are camera-0 trajectories. The ground truth is dense (frames 0..N-1), or sparse with the
estimate scored piece by piece between its holes. The estimate may cover a subset of its frames
(13-column files), in which case drift uses the segments whose ends both have an estimate,
RTE/RRE the pairs of adjacent frames, ATE the common frames, and the path length the ground truth
from the first estimated frame to the last. Where the scans skip frames (``breaks``: nothing was
registered across), each unbroken piece is scored on its own and the results pooled.

The drift (t_rel, r_rel) keeps the devkit's own arithmetic on the poses as read; ATE and RTE/RRE
are computed on true rotations (:func:`kittiodom.transforms.nearest_rigid`), so that rounded pose
files score as their unrounded originals.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from kittiodom.eval.align import align
from kittiodom.eval.ate import ate_rmse, frame_pose_errors
from kittiodom.eval.devkit32 import segment_errors32
from kittiodom.eval.drift import LENGTHS, Segments, pool, segment_errors
from kittiodom.eval.rpe import frame_errors
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import nearest_rigid

DEVKIT_MODES: tuple[str, ...] = ("float64", "float32")
"""Drift arithmetic: the devkit's definition in float64, or the official binary's float32."""

METRIC_KEYS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m", "rte_rmse_m", "rre_deg", "rre_rmse_deg", "frames",
               "segments", "path_length_m",
               "rte_median_m", "rte_std_m", "rte_max_m", "rre_median_deg", "rre_std_deg", "rre_max_deg",
               "ate_mean_m", "ate_median_m", "ate_std_m", "ate_max_m", "ate_rot_deg", "ate_rot_max_deg")
"""Every figure of a sequence. ``ate_m`` is the RMSE of the aligned positions' distances (m);
``ate_rot_deg`` the RMSE of the angle of ``G_i⁻¹ Ĝ_i`` between aligned ground-truth and estimated
rotations (deg, as evo's APE ``angle_deg``); ``*_std_*`` are population standard deviations
(ddof 0); medians and maxima over the frames (ATE) or the consecutive frame pairs (RTE, RRE)."""


@dataclass
class SequenceMetrics:
    """The scores of one estimated trajectory against its ground truth."""

    values: dict[str, float]
    segments: Segments
    pair_frames: np.ndarray
    """Source frame index of each scored consecutive pair."""
    rte_m: np.ndarray
    rre_deg: np.ndarray
    ate_errors_m: np.ndarray
    """Distance (m) between the aligned ground-truth and estimated position of each scored frame."""
    ate_rot_errors_deg: np.ndarray
    """Angle (deg) of ``G_i⁻¹ Ĝ_i`` between the aligned rotations of each scored frame."""
    gt_aligned: Trajectory
    est_aligned: Trajectory
    alignment: dict


def evaluate_sequence(
    gt: Trajectory,
    est: Trajectory,
    alignment: str = "none",
    lengths: tuple[float, ...] = LENGTHS,
    devkit: str = "float64",
    breaks: tuple[int, ...] | list[int] | np.ndarray = (),
) -> SequenceMetrics:
    """Score ``est`` against ``gt`` (camera-0 poses) after ``alignment`` (see :mod:`kittiodom.eval.align`).

    ``devkit`` picks the drift arithmetic: ``float64`` (the devkit's definition, default) or
    ``float32`` (the official binary's, :mod:`kittiodom.eval.devkit32`); other metrics are float64.

    ``breaks`` are frames that start a new piece of the estimate (the scans skip frames before them:
    nothing was registered across). The estimate is then scored piece by piece, as are the pieces
    between the holes of a sparse ``gt`` (a scan folder's per-scan ground truth): each piece is
    aligned and anchored on its own; drift segments, RTE/RRE pairs and the path length lie within
    one piece; ``ate_m`` is the RMSE over all pieces' frames. One-frame pieces score nothing.
    """
    if devkit not in DEVKIT_MODES:
        raise ValueError(f"unknown devkit arithmetic {devkit!r}; choose one of {', '.join(DEVKIT_MODES)}")
    cuts = _piece_starts(gt, est, breaks)
    if len(cuts) or not gt.is_dense:
        return _evaluate_pieces(gt, est, alignment, lengths, devkit, cuts)
    return _evaluate_whole(gt, est, alignment, lengths, devkit)


def _values(segments: Segments, ate_m: float, rte: np.ndarray, rre: np.ndarray, frames: int,
            path_length_m: float, ate_err: np.ndarray, ate_rot: np.ndarray) -> dict[str, float]:
    """The :data:`METRIC_KEYS` entries from the segments, ATE, the per-pair and per-frame errors and the counts."""
    def stat(fn):
        return lambda x: float(fn(x)) if len(x) else float("nan")

    mean, median, std, top = stat(np.mean), stat(np.median), stat(np.std), stat(np.max)
    rms = stat(lambda x: np.sqrt((x**2).mean()))
    return {
        "t_rel_pct": segments.t_rel_pct,
        "r_rel_deg_per_100m": segments.r_rel_deg_per_100m,
        "ate_m": ate_m,
        "rte_m": mean(rte),
        "rte_rmse_m": rms(rte),
        "rre_deg": mean(rre),
        "rre_rmse_deg": rms(rre),
        "frames": int(frames),
        "segments": int(len(segments)),
        "path_length_m": path_length_m,
        "rte_median_m": median(rte),
        "rte_std_m": std(rte),
        "rte_max_m": top(rte),
        "rre_median_deg": median(rre),
        "rre_std_deg": std(rre),
        "rre_max_deg": top(rre),
        "ate_mean_m": mean(ate_err),
        "ate_median_m": median(ate_err),
        "ate_std_m": std(ate_err),
        "ate_max_m": top(ate_err),
        "ate_rot_deg": rms(ate_rot),
        "ate_rot_max_deg": top(ate_rot),
    }


def _piece_starts(gt: Trajectory, est: Trajectory, breaks) -> np.ndarray:
    """Indices k into ``est.frames`` where a piece starts (k ≥ 1): a break, or a hole in ``gt`` between
    frames k-1 and k."""
    frames = est.frames
    if len(frames) < 2:
        raise ValueError("an estimate needs at least two frames")
    at = np.searchsorted(gt.frames, frames)
    inside = at < len(gt.frames)
    if not inside.all() or np.any(gt.frames[at[inside]] != frames[inside]):
        lacking = frames[~inside] if not inside.all() else frames[inside][gt.frames[at[inside]] != frames[inside]]
        raise ValueError(f"estimate has frame {int(lacking[0])} but the ground truth has no pose for it")
    cut = np.isin(frames[1:], np.asarray(breaks, dtype=np.int64))
    if not gt.is_dense:
        cut |= np.diff(at) != np.diff(frames)
    return np.flatnonzero(cut) + 1


def _evaluate_pieces(gt: Trajectory, est: Trajectory, alignment: str, lengths: tuple[float, ...], devkit: str,
                     cuts: np.ndarray) -> SequenceMetrics:
    at = np.searchsorted(gt.frames, est.frames)
    world = np.linalg.inv(gt.poses[at[0]])
    parts: list[tuple[int, SequenceMetrics]] = []
    for idx in np.split(np.arange(len(est.frames)), cuts):
        if len(idx) < 2:
            continue
        first = int(est.frames[idx[0]])
        local_gt = Trajectory.dense(gt.poses[at[idx[0]]:at[idx[-1]] + 1])
        local_est = Trajectory(est.poses[idx], est.frames[idx] - first)
        parts.append((first, _evaluate_whole(local_gt, local_est, alignment, lengths, devkit)))
    if not parts:
        raise ValueError("no two consecutive frames to score: every piece between the gaps holds one frame")
    segments = pool([replace(m.segments, first_frame=m.segments.first_frame + first) for first, m in parts])
    rte = np.concatenate([m.rte_m for _, m in parts])
    rre = np.concatenate([m.rre_deg for _, m in parts])
    frames = np.concatenate([m.gt_aligned.frames + first for first, m in parts])
    sq = sum(m.values["ate_m"] ** 2 * m.values["frames"] for _, m in parts)
    ate_err = np.concatenate([m.ate_errors_m for _, m in parts])
    ate_rot = np.concatenate([m.ate_rot_errors_deg for _, m in parts])

    def placed(first: int, poses: np.ndarray) -> np.ndarray:  # a piece drawn where its ground truth starts
        return world @ gt.poses[np.searchsorted(gt.frames, first)] @ poses

    values = _values(segments, float(np.sqrt(sq / len(frames))), rte, rre, len(frames),
                     float(sum(m.values["path_length_m"] for _, m in parts)), ate_err, ate_rot)
    values["pieces"] = len(parts)
    return SequenceMetrics(
        values,
        segments,
        np.concatenate([m.pair_frames + first for first, m in parts]),
        rte,
        rre,
        ate_err,
        ate_rot,
        Trajectory(np.concatenate([placed(f, m.gt_aligned.poses) for f, m in parts]), frames),
        Trajectory(np.concatenate([placed(f, m.est_aligned.poses) for f, m in parts]), frames),
        {**parts[0][1].alignment, "pieces": [m.alignment for _, m in parts]},
    )


def _evaluate_whole(gt: Trajectory, est: Trajectory, alignment: str, lengths: tuple[float, ...],
                    devkit: str) -> SequenceMetrics:
    n = len(gt)
    frames = est.frames
    if len(frames) < 2:
        raise ValueError("an estimate needs at least two frames")
    if frames[-1] >= n:
        raise ValueError(f"estimate has frame {int(frames[-1])} but the ground truth only {n} frames")
    gt_common, est_common, info = align(gt.poses[frames], est.poses, alignment)
    anchor = np.linalg.inv(gt.poses[frames[0]])
    gt_full = anchor @ gt.poses
    est_full = gt_full.copy()
    est_full[frames] = est_common
    available = np.zeros(n, dtype=bool)
    available[frames] = True
    inv_gt_full = np.linalg.inv(gt_full)
    inv_est_full = inv_gt_full.copy()
    inv_est_full[frames] = np.linalg.inv(est_common)
    sparse = None if len(frames) == n else available
    if devkit == "float32":
        segments = segment_errors32(gt_full, est_full, sparse, lengths, inv_gt=inv_gt_full, inv_est=inv_est_full,
                                    distance_poses=gt.poses)
    else:
        segments = segment_errors(gt_full, est_full, sparse, lengths, inv_gt=inv_gt_full, inv_est=inv_est_full)
    consecutive = np.diff(frames) == 1
    gt_rigid, est_rigid, _ = align(nearest_rigid(gt.poses[frames]), nearest_rigid(est.poses), alignment)
    rte, rre = frame_errors(gt_rigid, est_rigid, consecutive)
    ate_err, ate_rot = frame_pose_errors(gt_rigid, est_rigid)
    values = _values(segments, ate_rmse(gt_rigid, est_rigid), rte, rre, len(frames),
                     float(Trajectory.dense(gt_full[frames[0]:frames[-1] + 1]).path_length()), ate_err, ate_rot)
    return SequenceMetrics(
        values,
        segments,
        frames[:-1][consecutive],
        rte,
        rre,
        ate_err,
        ate_rot,
        Trajectory(gt_common, frames),
        Trajectory(est_common, frames),
        info,
    )
