"""A deliberately plain port of the KITTI odometry devkit and the kitti-odom-eval toolbox.

This is the *reference* the vectorized metrics in ``eval/`` are checked against, so it shares
no code with them: plain Python loops, one 4x4 ``np.linalg.inv`` at a time, poses kept in a
``{frame: 4x4}`` dict as the toolbox does. Written from the devkit's definitions
(``evaluate_odometry.cpp``: ``trajectoryDistances``, ``lastFrameFromSegmentLength``,
``rotationError``, ``translationError``, ``calcSequenceErrors``, ``saveErrorPlots``) and the
toolbox's alignment (re-anchor at the first estimated frame, then ``scale`` / Umeyama), in
float64 throughout (the devkit itself uses float32 distances; the toolbox float64). The
``*32`` functions at the end port the binary's float32 arithmetic the same plain way.

Sparse (13-column) estimates: a segment counts only when both its ends have an estimate, and
distances run along the full ground truth; RTE/RRE use the pairs of adjacent frames that are
both present; ATE the estimated frames.

Units of the returned figures: ``t_rel_pct`` percent, ``r_rel_deg_per_100m`` degrees per
100 m, ``ate_m`` / ``rte_m`` metres, ``rre_deg`` degrees.
"""

from __future__ import annotations

import math

import numpy as np

LENGTHS = [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0]
STEP_SIZE = 10


# ----------------------------------------------------------------------------------------------
# files


def load_poses(path) -> dict[int, np.ndarray]:
    """``{frame: 4x4}`` from a KITTI pose file; 13-column lines carry the frame index first."""
    poses = {}
    with open(path) as f:
        count = 0
        for line in f:
            values = line.split()
            if not values:
                continue
            if len(values) == 13:
                frame = int(float(values[0]))
                values = values[1:]
            else:
                frame = count
            P = np.eye(4)
            for k in range(12):
                P[k // 4, k % 4] = float(values[k])
            poses[frame] = P
            count += 1
    return poses


# ----------------------------------------------------------------------------------------------
# devkit


def trajectory_distances(poses: dict[int, np.ndarray]) -> list[float]:
    """Distance along the path at each frame (sorted frame order), starting at 0."""
    frames = sorted(poses)
    dist = [0.0]
    for i in range(len(frames) - 1):
        P1 = poses[frames[i]]
        P2 = poses[frames[i + 1]]
        dx = P1[0, 3] - P2[0, 3]
        dy = P1[1, 3] - P2[1, 3]
        dz = P1[2, 3] - P2[2, 3]
        dist.append(dist[i] + math.sqrt(dx * dx + dy * dy + dz * dz))
    return dist


def last_frame_from_segment_length(dist: list[float], first_frame: int, length: float) -> int:
    for i in range(first_frame, len(dist)):
        if dist[i] > dist[first_frame] + length:
            return i
    return -1


def rotation_error(E: np.ndarray) -> float:
    a = E[0, 0]
    b = E[1, 1]
    c = E[2, 2]
    d = 0.5 * (a + b + c - 1.0)
    return math.acos(max(min(d, 1.0), -1.0))


def translation_error(E: np.ndarray) -> float:
    dx = E[0, 3]
    dy = E[1, 3]
    dz = E[2, 3]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def calc_sequence_errors(
    poses_gt: dict[int, np.ndarray], poses_result: dict[int, np.ndarray], lengths=LENGTHS, step_size=STEP_SIZE
) -> list[tuple[int, float, float, float, float]]:
    """Devkit segments: ``(first_frame, r_err rad/m, t_err 1/1, length m, speed m/s)``.

    ``poses_gt`` must hold frames 0..N-1; a segment is used only when ``poses_result`` has
    both its first and last frame.
    """
    err = []
    dist = trajectory_distances(poses_gt)
    for first_frame in range(0, len(poses_gt), step_size):
        for length in lengths:
            last_frame = last_frame_from_segment_length(dist, first_frame, length)
            if last_frame == -1:
                continue
            if first_frame not in poses_result or last_frame not in poses_result:
                continue
            pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            r_err = rotation_error(pose_error)
            t_err = translation_error(pose_error)
            num_frames = float(last_frame - first_frame + 1)
            speed = length / (0.1 * num_frames)
            err.append((first_frame, r_err / length, t_err / length, length, speed))
    return err


def mean_errors(err) -> tuple[float, float]:
    """``(t_rel_pct, r_rel_deg_per_100m)`` over all segments (nan without any)."""
    if not err:
        return math.nan, math.nan
    t_sum = 0.0
    r_sum = 0.0
    for e in err:
        r_sum += e[1]
        t_sum += e[2]
    return t_sum / len(err) * 100.0, math.degrees(r_sum / len(err)) * 100.0


def _binned(err, column: int, centre: float, half_width: float) -> tuple[float, float, float, int] | None:
    """saveErrorPlots for one bin: the segments whose ``column`` lies within ``half_width`` of ``centre``."""
    t_err = 0.0
    r_err = 0.0
    num = 0
    for e in err:
        if abs(e[column] - centre) < half_width:
            t_err += e[2]
            r_err += e[1]
            num += 1
    if num > 2.5:
        return (centre, t_err / num * 100.0, math.degrees(r_err / num) * 100.0, num)
    return None


def errors_by_length(err, lengths=LENGTHS) -> list[tuple[float, float, float, int]]:
    """saveErrorPlots per length: ``(length, t_rel_pct, r_rel_deg_per_100m, num)`` where num > 2.5."""
    out = []
    for length in lengths:
        row = _binned(err, 3, length, 1.0)
        if row is not None:
            out.append(row)
    return out


def errors_by_speed(err) -> list[tuple[float, float, float, int]]:
    """saveErrorPlots per speed (2, 4, … 24 m/s, ±2): ``(speed, t_rel_pct, r_rel_deg_per_100m, num)``."""
    out = []
    speed = 2.0
    while speed < 25.0:
        row = _binned(err, 4, speed, 2.0)
        if row is not None:
            out.append(row)
        speed += 2.0
    return out


# ----------------------------------------------------------------------------------------------
# toolbox alignment


def umeyama(x: list, y: list, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """``R, t, c`` minimising Σ‖y_i − (c R x_i + t)‖² for lists of 3-vectors, with explicit sums."""
    n = len(x)
    mean_x = [0.0, 0.0, 0.0]
    mean_y = [0.0, 0.0, 0.0]
    for i in range(n):
        for k in range(3):
            mean_x[k] += x[i][k]
            mean_y[k] += y[i][k]
    mean_x = [v / n for v in mean_x]
    mean_y = [v / n for v in mean_y]
    sigma_x = 0.0
    cov = np.zeros((3, 3))
    for i in range(n):
        dx = [x[i][k] - mean_x[k] for k in range(3)]
        dy = [y[i][k] - mean_y[k] for k in range(3)]
        sigma_x += dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2]
        for r in range(3):
            for c in range(3):
                cov[r, c] += dy[r] * dx[c]
    sigma_x /= n
    cov /= n
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = (d[0] * S[0, 0] + d[1] * S[1, 1] + d[2] * S[2, 2]) / sigma_x if with_scale else 1.0
    t = np.array([mean_y[k] - scale * (R[k, 0] * mean_x[0] + R[k, 1] * mean_x[1] + R[k, 2] * mean_x[2]) for k in range(3)])
    return R, t, scale


def align(poses_gt: dict, poses_result: dict, method: str) -> tuple[dict, dict, float]:
    """Toolbox alignment: re-anchor both at the first estimated frame, then ``method``.

    The whole ground truth is re-anchored (its distances stay those of the full path).
    Returns new dicts and the scale applied.
    """
    first = sorted(poses_result)[0]
    inv_gt0 = np.linalg.inv(poses_gt[first])
    inv_res0 = np.linalg.inv(poses_result[first])
    gt = {k: inv_gt0 @ P for k, P in poses_gt.items()}
    res = {k: inv_res0 @ P for k, P in poses_result.items()}
    scale = 1.0
    if method == "none":
        return gt, res, scale
    if method == "scale":
        num = 0.0
        den = 0.0
        for k in res:
            for j in range(3):
                num += gt[k][j, 3] * res[k][j, 3]
                den += res[k][j, 3] * res[k][j, 3]
        scale = num / den
        for k in res:
            res[k] = res[k].copy()
            res[k][:3, 3] *= scale
        return gt, res, scale
    if method in ("se3", "sim3"):
        xs = [res[k][:3, 3] for k in sorted(res)]
        ys = [gt[k][:3, 3] for k in sorted(res)]
        R, t, scale = umeyama(xs, ys, with_scale=method == "sim3")
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = t
        for k in res:
            P = res[k].copy()
            P[:3, 3] *= scale
            res[k] = M @ P
        return gt, res, scale
    raise ValueError(method)


# ----------------------------------------------------------------------------------------------
# ATE, RTE / RRE


def ate(gt: dict, res: dict) -> float:
    total = 0.0
    for k in res:
        d2 = 0.0
        for j in range(3):
            d = gt[k][j, 3] - res[k][j, 3]
            d2 += d * d
        total += d2
    return math.sqrt(total / len(res))


def frame_errors(gt: dict, res: dict) -> tuple[list[int], list[float], list[float]]:
    """Per adjacent pair (i, i+1) both estimated: ``frames, rte_m, rre_deg``."""
    frames, rte, rre = [], [], []
    for i in sorted(res):
        if i + 1 not in res:
            continue
        gt_rel = np.linalg.inv(gt[i]) @ gt[i + 1]
        res_rel = np.linalg.inv(res[i]) @ res[i + 1]
        E = np.linalg.inv(gt_rel) @ res_rel
        frames.append(i)
        rte.append(translation_error(E))
        rre.append(math.degrees(rotation_error(E)))
    return frames, rte, rre


def _mean(v: list[float]) -> float:
    if not v:
        return math.nan
    total = 0.0
    for x in v:
        total += x
    return total / len(v)


def _rms(v: list[float]) -> float:
    if not v:
        return math.nan
    total = 0.0
    for x in v:
        total += x * x
    return math.sqrt(total / len(v))


def nearest_rotation(P: np.ndarray) -> np.ndarray:
    """``P`` with its rotation block replaced by the nearest rotation: ``U diag(1, 1, det(U V^T)) V^T``."""
    U, _, Vt = np.linalg.svd(P[:3, :3])
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    out = P.copy()
    out[:3, :3] = U @ D @ Vt
    return out


def evaluate(poses_gt: dict, poses_result: dict, method: str = "none") -> dict:
    """All figures of one sequence, plus the raw segments and curves.

    The drift on the poses as read (the devkit's arithmetic); ATE and RTE/RRE on true rotations
    (each rotation block projected to the nearest rotation before alignment, docs/conventions.md).
    """
    gt, res, scale = align(poses_gt, poses_result, method)
    err = calc_sequence_errors(gt, res)
    t_rel, r_rel = mean_errors(err)
    rigid_gt, rigid_res, _ = align({k: nearest_rotation(v) for k, v in poses_gt.items()},
                                   {k: nearest_rotation(v) for k, v in poses_result.items()}, method)
    frames, rte, rre = frame_errors(rigid_gt, rigid_res)
    return {
        "t_rel_pct": t_rel,
        "r_rel_deg_per_100m": r_rel,
        "ate_m": ate(rigid_gt, rigid_res),
        "rte_m": _mean(rte),
        "rte_rmse_m": _rms(rte),
        "rre_deg": _mean(rre),
        "rre_rmse_deg": _rms(rre),
        "frames": len(res),
        "segments": len(err),
        "scale": scale,
        "errors": err,
        "by_length": errors_by_length(err),
        "by_speed": errors_by_speed(err),
        "pair_frames": frames,
        "rte": rte,
        "rre": rre,
    }


# ----------------------------------------------------------------------------------------------
# the official binary's float32 arithmetic (evaluate_odometry.cpp as compiled: ``float`` distances,
# errors and sums; ``double`` matrices), one scalar at a time with numpy float32 scalars


F32 = np.float32


def trajectory_distances32(poses: dict[int, np.ndarray]) -> list:
    """``vector<float> dist``: ``float dx = P1 - P2`` (double difference), ``dist[i-1] + sqrt(...)`` in float."""
    frames = sorted(poses)
    dist = [F32(0.0)]
    for i in range(1, len(frames)):
        P1 = poses[frames[i - 1]]
        P2 = poses[frames[i]]
        dx = F32(P1[0, 3] - P2[0, 3])
        dy = F32(P1[1, 3] - P2[1, 3])
        dz = F32(P1[2, 3] - P2[2, 3])
        dist.append(F32(dist[i - 1] + np.sqrt(F32(dx * dx + dy * dy + dz * dz))))
    return dist


def last_frame_from_segment_length32(dist: list, first_frame: int, length) -> int:
    for i in range(first_frame, len(dist)):
        if dist[i] > F32(dist[first_frame] + length):
            return i
    return -1


def rotation_error32(E: np.ndarray):
    a = F32(E[0, 0])
    b = F32(E[1, 1])
    c = F32(E[2, 2])
    d = F32(0.5 * (float(F32(F32(a + b) + c)) - 1.0))  # float + float, then double arithmetic, stored as float
    d = max(min(d, F32(1.0)), F32(-1.0))
    return F32(math.acos(float(d)))  # acosf, correctly rounded


def translation_error32(E: np.ndarray):
    dx = F32(E[0, 3])
    dy = F32(E[1, 3])
    dz = F32(E[2, 3])
    return np.sqrt(F32(F32(dx * dx + dy * dy) + dz * dz))


def calc_sequence_errors32(poses_gt: dict, poses_result: dict, lengths=LENGTHS, step_size=STEP_SIZE) -> list:
    """``calcSequenceErrors`` in float32: ``(first_frame, r_err, t_err, len, speed)``, floats as ``np.float32``."""
    err = []
    dist = trajectory_distances32(poses_gt)
    for first_frame in range(0, len(poses_gt), step_size):
        for length in lengths:
            length = F32(length)
            last_frame = last_frame_from_segment_length32(dist, first_frame, length)
            if last_frame == -1:
                continue
            pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            r_err = rotation_error32(pose_error)
            t_err = translation_error32(pose_error)
            num_frames = F32(last_frame - first_frame + 1)
            speed = F32(float(length) / (0.1 * float(num_frames)))
            err.append((first_frame, F32(r_err / length), F32(t_err / length), length, speed))
    return err


def save_stats32(err) -> tuple[float, float]:
    """``saveStats``: float32 sums in order over float32 count; ``(t_rel_pct, r_rel_deg_per_100m)``."""
    t_err = F32(0.0)
    r_err = F32(0.0)
    for e in err:
        t_err = F32(t_err + e[2])
        r_err = F32(r_err + e[1])
    num = F32(len(err))
    return float(F32(t_err / num)) * 100.0, math.degrees(float(F32(r_err / num))) * 100.0
