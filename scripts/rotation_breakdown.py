"""Where an estimator's frame-to-frame rotation error comes from: yaw, pitch and roll separately.

    python scripts/rotation_breakdown.py EVAL_DIR/LABEL --gt KITTI_ROOT/poses [--sequences 09 10]
        [--compare OTHER_EVAL_DIR] [--csv OUT.csv]

For each sequence it reads the estimated poses ``SEQ.txt`` of an ``evaluate`` folder and the
ground truth (both KITTI camera-frame poses; the estimate's frame indices, where it has them,
pick the ground truth's poses), takes the frame-to-frame rotations ``ΔR_i = R_i⁻¹ R_{i+1}`` of each
pair of consecutive frames and splits them into Euler angles about the camera's axes: yaw
about y (down), pitch about x (right), roll about z (forward), in degrees. Per axis it prints the
slope and correlation of a least-squares fit of estimated against true angle, the mean absolute
error and the mean absolute true change (an axis whose error equals its true change is not
learned). It also prints the RRE (mean rotation angle of ``ΔR_gt⁻¹ ΔR̂``, degrees, as
``evaluate``) and what it would be with the true yaw, or the true pitch and roll, put in place of
the estimated ones.

Where the estimate holds every frame of the sequence, it also splits the drift: the devkit's
t_rel (%) and r_rel (°/100 m) of the estimate re-chained from its own frame-to-frame motions, and
the t_rel it would have with the true yaw, the true rotation, or the true translation put in
(the rest of each motion kept). A drift that falls most with the true yaw comes from the turns;
the yaw's share is split again into what the shrinking of the turns alone (the slope of a line
through the origin) and the scatter around that line alone would drift.

With ``--compare OTHER_EVAL_DIR`` (another estimate of every frame, e.g. the same model after one
iteration, ``--param iterations=1``), it also scores the two mixed: this estimate's rotations with
the other's translations and the other's rotations with this estimate's translations, which says
whether the difference between two estimates' drift lies in their turns or in their translations.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from kittiodom.errors import InputError
from kittiodom.eval.drift import Segments, segment_errors
from kittiodom.kitti import read_poses
from kittiodom.labels import ego_motion, integrate
from kittiodom.trajectory import Trajectory

AXES = ("yaw", "pitch", "roll")
ORDER = "YXZ"
"""Euler order of the camera frame: yaw about y first, then pitch about x, then roll about z."""


def _angles(P: np.ndarray, consecutive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (M, 3, 3) from each pose (N, 4, 4) to the next where ``consecutive`` (N-1,) holds,
    and their ``yaw pitch roll`` degrees."""
    dR = (np.swapaxes(P[:-1, :3, :3], -1, -2) @ P[1:, :3, :3])[consecutive]
    return dR, Rotation.from_matrix(dR).as_euler(ORDER, degrees=True)


def _rre(true: np.ndarray, angles: np.ndarray) -> float:
    R = Rotation.from_euler(ORDER, angles, degrees=True)
    return float(np.degrees((Rotation.from_matrix(true).inv() * R).magnitude()).mean())


def _chain(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses (M+1, 4, 4) from the identity through ego-motions ``[R | t]`` (M, 3, 3), (M, 3)."""
    M = np.tile(np.eye(4), (len(R), 1, 1))
    M[:, :3, :3], M[:, :3, 3] = R, t
    return integrate(np.linalg.inv(M))


def _every_frame_steps(truth: Trajectory, estimates: tuple[Trajectory, ...], message: str) -> list[np.ndarray]:
    """Ego-motions (N-1, 4, 4) of the truth and of each estimate, which must hold every frame of
    the sequence in order (a ``ValueError`` with ``message`` otherwise)."""
    frames = np.arange(len(truth))
    if any(len(e) != len(truth) or not np.array_equal(e.frames, frames) for e in estimates):
        raise ValueError(message)
    return [ego_motion(trajectory.poses) for trajectory in (truth, *estimates)]


def _segments_of(true_step: np.ndarray) -> Callable[[np.ndarray, np.ndarray], Segments]:
    """Devkit segment errors, against the truth of these ego-motions, of the poses chained from
    ego-motions ``[R | t]``."""
    gt0 = _chain(true_step[:, :3, :3], true_step[:, :3, 3])
    return lambda R, t: segment_errors(gt0, _chain(R, t))


def drift_breakdown(estimate: Trajectory, truth: Trajectory) -> dict[str, float]:
    """Devkit t_rel (%) and r_rel (°/100 m) of the estimate's frame-to-frame motions chained, and
    its t_rel with the true yaw, the true rotation or the true translation of each motion put in.

    The yaw's error is also split along the least-squares line through the origin of estimated
    against true yaw: ``yaw_shrink_only`` puts in the true yaw times the line's slope (the turns
    shrunk, nothing else), ``yaw_scatter_only`` the true yaw plus the residuals around the line
    (scatter and any constant offset, the turns not shrunk).

    Needs an estimate of every frame of the sequence, in order (a ``ValueError`` otherwise).
    """
    true_step, est_step = _every_frame_steps(truth, (estimate,), "the drift breakdown needs an estimate of every frame")
    true_R, true_t = true_step[:, :3, :3], true_step[:, :3, 3]
    est_R, est_t = est_step[:, :3, :3], est_step[:, :3, 3]
    est_a = Rotation.from_matrix(est_R).as_euler(ORDER)
    true_yaw = Rotation.from_matrix(true_R).as_euler(ORDER)[:, 0]
    slope = float(true_yaw @ est_a[:, 0] / (true_yaw @ true_yaw)) if true_yaw.any() else 1.0
    segments = _segments_of(true_step)

    def with_yaw(yaw: np.ndarray) -> np.ndarray:
        angles = est_a.copy()
        angles[:, 0] = yaw
        return Rotation.from_euler(ORDER, angles).as_matrix()

    def t_rel(R: np.ndarray, t: np.ndarray) -> float:
        return segments(R, t).t_rel_pct

    mine = segments(est_R, est_t)
    return {
        "t_rel_pct": mine.t_rel_pct,
        "r_rel_deg_per_100m": mine.r_rel_deg_per_100m,
        "t_rel_true_yaw_pct": t_rel(with_yaw(true_yaw), est_t),
        "t_rel_yaw_shrink_only_pct": t_rel(with_yaw(slope * true_yaw), est_t),
        "t_rel_yaw_scatter_only_pct": t_rel(with_yaw(true_yaw + est_a[:, 0] - slope * true_yaw), est_t),
        "t_rel_true_rotation_pct": t_rel(true_R, est_t),
        "t_rel_true_translation_pct": t_rel(est_R, true_t),
    }


def mixed_drift(estimate: Trajectory, other: Trajectory, truth: Trajectory) -> dict[str, float]:
    """Devkit t_rel (%) of ``other``, and of the frame-to-frame motions of the two estimates
    mixed: ``estimate``'s rotations with ``other``'s translations, and ``other``'s rotations with
    ``estimate``'s translations. Both estimates need every frame (a ``ValueError`` otherwise)."""
    true_step, mine, theirs = _every_frame_steps(truth, (estimate, other),
                                                 "mixing two estimates needs an estimate of every frame in both")
    segments = _segments_of(true_step)
    return {
        "other_t_rel_pct": segments(theirs[:, :3, :3], theirs[:, :3, 3]).t_rel_pct,
        "t_rel_other_translation_pct": segments(mine[:, :3, :3], theirs[:, :3, 3]).t_rel_pct,
        "t_rel_other_rotation_pct": segments(theirs[:, :3, :3], mine[:, :3, 3]).t_rel_pct,
    }


def breakdown(estimate: Trajectory, truth: Trajectory) -> dict[str, float]:
    """The figures of one sequence from estimated and true camera-frame trajectories, over the
    estimate's pairs of consecutive frames."""
    try:
        truth_poses = truth.select(estimate.frames).poses
    except KeyError:
        raise ValueError(f"the estimate has frames up to {int(estimate.frames[-1])}, "
                         f"the ground truth {len(truth)} poses") from None
    consecutive = np.diff(estimate.frames) == 1
    if not consecutive.any():
        raise ValueError("the estimate has no two consecutive frames")
    true_R, true_a = _angles(truth_poses, consecutive)
    est_R, est_a = _angles(estimate.poses, consecutive)
    out: dict[str, float] = {"pairs": len(true_R)}
    out["rre_deg"] = float(np.degrees((Rotation.from_matrix(true_R).inv() * Rotation.from_matrix(est_R)).magnitude()).mean())
    for k, axis in enumerate(AXES):
        t, e = true_a[:, k], est_a[:, k]
        out[f"{axis}_slope"] = float(np.polyfit(t, e, 1)[0]) if np.ptp(t) > 0 else float("nan")
        out[f"{axis}_corr"] = float(np.corrcoef(t, e)[0, 1]) if np.std(t) > 0 and np.std(e) > 0 else float("nan")
        out[f"{axis}_mean_abs_error_deg"] = float(np.abs(e - t).mean())
        out[f"{axis}_mean_abs_true_deg"] = float(np.abs(t).mean())
    with_yaw = est_a.copy()
    with_yaw[:, 0] = true_a[:, 0]
    with_pitch_roll = est_a.copy()
    with_pitch_roll[:, 1:] = true_a[:, 1:]
    out["rre_true_yaw_deg"] = _rre(true_R, with_yaw)
    out["rre_true_pitch_roll_deg"] = _rre(true_R, with_pitch_roll)
    try:
        out.update(drift_breakdown(estimate, truth))
    except ValueError:
        pass
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("estimate", type=Path, help="an evaluate folder of one estimator (holds SEQ.txt)")
    ap.add_argument("--gt", type=Path, required=True, help="folder of the true poses SEQ.txt (KITTI_ROOT/poses)")
    ap.add_argument("--sequences", nargs="+", help="default: every SEQ.txt of the estimate folder")
    ap.add_argument("--compare", type=Path, metavar="OTHER_EVAL_DIR",
                    help="another evaluate folder of the same sequences: also score the two estimates' rotations and "
                         "translations mixed")
    ap.add_argument("--csv", type=Path, help="also write the table here")
    args = ap.parse_args(argv)
    try:
        sequences = args.sequences or sorted(p.stem for p in args.estimate.glob("[0-9][0-9].txt"))
        if not sequences:
            raise InputError("no SEQ.txt poses in the estimate folder", args.estimate)
        rows = []
        for seq in sequences:
            est, gt = args.estimate / f"{seq}.txt", args.gt / f"{seq}.txt"
            estimate, truth = read_poses(est), read_poses(gt)
            try:
                rows.append({"sequence": seq, **breakdown(estimate, truth)})
            except ValueError as exc:
                raise InputError(str(exc), est) from None
            if args.compare:
                other = args.compare / f"{seq}.txt"
                try:
                    rows[-1].update(mixed_drift(estimate, read_poses(other), truth))
                except ValueError as exc:
                    raise InputError(str(exc), other) from None
    except InputError as exc:
        print(f"rotation_breakdown: {exc}", file=sys.stderr)
        return 2
    table = pd.DataFrame(rows).set_index("sequence")
    print(table.astype(object).T.to_string(formatters=None, float_format=lambda v: f"{v:.3f}"))
    if args.csv:
        table.to_csv(args.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
