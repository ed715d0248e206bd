"""All metrics of one sequence: KITTI drift, ATE, RTE/RRE.

Inputs are camera-0 trajectories. The ground truth is dense (frames 0..N-1); the estimate may
cover a subset of its frames (13-column files), in which case drift uses the segments whose ends
both have an estimate, RTE/RRE the pairs of adjacent frames, ATE the common frames, and the path
length the ground truth from the first estimated frame to the last.

The drift (t_rel, r_rel) keeps the devkit's own arithmetic on the poses as read; ATE and RTE/RRE
are computed on true rotations (:func:`kittiodom.transforms.nearest_rigid`), so that rounded pose
files score as their unrounded originals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kittiodom.eval.align import align
from kittiodom.eval.ate import ate_rmse
from kittiodom.eval.devkit32 import segment_errors32
from kittiodom.eval.drift import LENGTHS, Segments, segment_errors
from kittiodom.eval.rpe import frame_errors
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import nearest_rigid

DEVKIT_MODES: tuple[str, ...] = ("float64", "float32")
"""Drift arithmetic: the devkit's definition in float64, or the official binary's float32."""

METRIC_KEYS = ("t_rel_pct", "r_rel_deg_per_100m", "ate_m", "rte_m", "rte_rmse_m", "rre_deg", "rre_rmse_deg", "frames",
               "segments", "path_length_m")


@dataclass
class SequenceMetrics:
    """The scores of one estimated trajectory against its ground truth."""

    values: dict[str, float]
    segments: Segments
    pair_frames: np.ndarray
    """Source frame index of each scored consecutive pair."""
    rte_m: np.ndarray
    rre_deg: np.ndarray
    gt_aligned: Trajectory
    est_aligned: Trajectory
    alignment: dict


def evaluate_sequence(
    gt: Trajectory,
    est: Trajectory,
    alignment: str = "none",
    lengths: tuple[float, ...] = LENGTHS,
    devkit: str = "float64",
) -> SequenceMetrics:
    """Score ``est`` against ``gt`` (camera-0 poses) after ``alignment`` (see :mod:`kittiodom.eval.align`).

    ``devkit`` picks the drift arithmetic: ``float64`` (the devkit's definition, default) or
    ``float32`` (the official binary's, :mod:`kittiodom.eval.devkit32`); other metrics are float64.
    """
    if devkit not in DEVKIT_MODES:
        raise ValueError(f"unknown devkit arithmetic {devkit!r}; choose one of {', '.join(DEVKIT_MODES)}")
    if not gt.is_dense:
        raise ValueError("ground truth must hold frames 0..N-1")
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
    values = {
        "t_rel_pct": segments.t_rel_pct,
        "r_rel_deg_per_100m": segments.r_rel_deg_per_100m,
        "ate_m": ate_rmse(gt_rigid, est_rigid),
        "rte_m": float(rte.mean()) if len(rte) else float("nan"),
        "rte_rmse_m": float(np.sqrt((rte**2).mean())) if len(rte) else float("nan"),
        "rre_deg": float(rre.mean()) if len(rre) else float("nan"),
        "rre_rmse_deg": float(np.sqrt((rre**2).mean())) if len(rre) else float("nan"),
        "frames": int(len(frames)),
        "segments": int(len(segments)),
        "path_length_m": float(Trajectory.dense(gt_full[frames[0]:frames[-1] + 1]).path_length()),
    }
    return SequenceMetrics(
        values,
        segments,
        frames[:-1][consecutive],
        rte,
        rre,
        Trajectory(gt_common, frames),
        Trajectory(est_common, frames),
        info,
    )
