"""Pitfalls: scores that are probably not what the user meant, found from the trajectories.

Each check returns :class:`Pitfall` records (a code, what was found, the likely fix); ``evaluate``
prints them on stderr and stores them in ``metrics.json``, and the report shows them. None of
them changes a figure: they say when a figure is likely meaningless.

- ``lidar-frame`` / ``camera-frame``: the estimate moves forward along the velodyne x axis while
  the ground truth moves along camera-0's z axis (or the reverse): poses in the other frame.
- ``not-orthonormal``: rotation blocks far from rotations (numbers rounded in the file).
- ``short-drive``: the ground-truth path is shorter than the shortest devkit segment, so
  ``t_rel`` / ``r_rel`` are undefined.
- ``no-ground-truth``: a KITTI sequence with public ground truth (00–10) scored without it.
- ``other-time-span``: a TUM estimate whose timestamps cover a different span than the frames.
- ``gaps``: the scans skip frames, so the run was scored as separate pieces.
- ``repeated-pose`` / ``pose-count``: the ground truth repeats a line exactly, or holds another
  number of poses than ``times.txt`` has times: a duplicated or lost line shifts every later pose.
- ``unscanned-frames``: the scans run from the ground truth's first frame without a gap but stop
  before its last: scans lost at the end, or a sequence still being written.
- ``incomplete-simulation``: ``simulate`` has not finished the sequence (its ``simulation.json``
  says so): it is still writing, or was interrupted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kittiodom.eval.drift import LENGTHS
from kittiodom.trajectory import Trajectory
from kittiodom.transforms import rigidity_error

PUBLIC_GROUND_TRUTH = tuple(f"{i:02d}" for i in range(11))
"""KITTI odometry sequences whose ground truth is public."""
ORTHONORMAL_TOLERANCE = 1e-4
"""Largest |RᵀR − I| entry before a warning (``%.4f`` rounding reaches a few 1e-4; full precision 1e-6)."""
FORWARD_SHARE = 0.7
"""Share of the frame-to-frame translation along one axis that makes it the forward axis."""
MIN_PATH_M = 5.0
"""A trajectory shorter than this tells no forward axis."""
AXES = "xyz"


@dataclass(frozen=True)
class Pitfall:
    """One probable mistake: ``code`` (stable, for scripts), what was found and the likely fix."""

    code: str
    message: str
    fix: str

    def as_dict(self) -> dict[str, str]:
        return {"code": self.code, "message": self.message, "fix": self.fix}

    def line(self, where: object) -> str:
        """The one-line warning printed on stderr, naming the file (or sequence) it is about."""
        return f"warning: {where}: {self.message}; {self.fix}"


def forward_axis(poses: np.ndarray) -> int | None:
    """The axis (0 x, 1 y, 2 z) along which the frame-to-frame motions of ``poses`` (N, 4, 4) mostly
    run, in each pose's own frame; ``None`` for a path under :data:`MIN_PATH_M` or no dominant axis."""
    if len(poses) < 2:
        return None
    step = np.linalg.solve(poses[:-1], poses[1:])[:, :3, 3]  # P_i⁻¹ P_{i+1}: the motion in frame i
    along = np.abs(step).sum(axis=0)
    total = float(np.linalg.norm(step, axis=1).sum())
    if total < MIN_PATH_M:
        return None
    axis = int(np.argmax(along))
    return axis if along[axis] >= FORWARD_SHARE * along.sum() else None


def frame_pitfalls(est: Trajectory, gt: Trajectory) -> list[Pitfall]:
    """``lidar-frame`` or ``camera-frame`` when estimate and ground truth move along different axes."""
    est_axis = forward_axis(est.poses)
    try:
        gt_poses = gt.select(est.frames).poses
    except KeyError:
        gt_poses = gt.poses
    gt_axis = forward_axis(gt_poses)
    if est_axis is None or gt_axis is None or est_axis == gt_axis:
        return []
    found = f"the estimate moves forward along {AXES[est_axis]}, the ground truth along {AXES[gt_axis]}"
    if est_axis == 0 and gt_axis == 2:
        return [Pitfall("lidar-frame", f"{found}: its poses look like LiDAR (velodyne) poses, the ground truth "
                        "is KITTI's camera-0", "read it with --param frame=velodyne (converted with the sequence's Tr)")]
    if est_axis == 2 and gt_axis == 0:
        return [Pitfall("camera-frame", f"{found}: its poses look like camera-0 poses, the ground truth is in "
                        "the scanner's frame", "convert one of them; a folder dataset scores in the scanner's frame")]
    return [Pitfall("other-axes", found, "check that both are in the same frame")]


def rotation_pitfalls(traj: Trajectory) -> list[Pitfall]:
    """``not-orthonormal`` when a rotation block deviates by more than :data:`ORTHONORMAL_TOLERANCE`."""
    worst = float(np.max(rigidity_error(traj.poses))) if len(traj) else 0.0
    if worst <= ORTHONORMAL_TOLERANCE:
        return []
    return [Pitfall("not-orthonormal", f"rotation blocks are up to {worst:.1e} from orthonormal (rounded numbers?)",
                    "ATE and RTE/RRE use their nearest rotations, t_rel/r_rel the blocks as read; "
                    "write poses with more digits")]


def short_drive_pitfalls(path_length_m: float, lengths: tuple[float, ...] = LENGTHS) -> list[Pitfall]:
    """``short-drive`` when the path is shorter than the shortest segment length."""
    if path_length_m >= min(lengths):
        return []
    return [Pitfall("short-drive", f"the ground-truth path is {path_length_m:.1f} m, shorter than the devkit's "
                    f"shortest segment ({min(lengths):g} m): t_rel and r_rel are undefined (—)",
                    "evaluate more frames, or compare ATE and RTE/RRE")]


def missing_ground_truth_pitfalls(sequence_id: str, poses_file: object) -> list[Pitfall]:
    """``no-ground-truth`` for a sequence of :data:`PUBLIC_GROUND_TRUTH` scored without its poses."""
    if sequence_id not in PUBLIC_GROUND_TRUTH:
        return []
    return [Pitfall("no-ground-truth", f"KITTI sequence {sequence_id} has public ground truth but {poses_file} "
                    "does not exist: no metric is computed",
                    "put the official poses/NN.txt (KITTI odometry ground truth) into the dataset's poses/ folder")]


def time_span_pitfalls(association: dict | None) -> list[Pitfall]:
    """``other-time-span`` when a TUM estimate's poses left frames unmatched at either end."""
    if not association or not association.get("unmatched"):
        return []
    first = (association.get("unmatched_times") or [None])[0]
    at = f" (first at {first:.6f} s)" if first is not None else ""
    return [Pitfall("other-time-span", f"{association['unmatched']} of {association['poses']} poses match no "
                    f"frame within {association['tolerance_s']:g} s{at}; they are not scored",
                    "check the timestamps' origin and unit (seconds from the first scan, as times.txt)")]


def gap_pitfalls(gaps: list[dict]) -> list[Pitfall]:
    """``gaps`` when the scans skip frames (``{"after": i, "frame": j}`` each): nothing was registered
    across, and each unbroken piece was scored on its own."""
    if not gaps:
        return []
    shown = ", ".join(f"{g['after']}→{g['frame']}" for g in gaps[:3]) + (" …" if len(gaps) > 3 else "")
    return [Pitfall("gaps", f"the scans skip frames at {len(gaps)} place{'s' * (len(gaps) > 1)} ({shown}): "
                    f"scored as {len(gaps) + 1} pieces, {len(gaps)} pair{'s' * (len(gaps) > 1)} across not registered",
                    "add the missing scans if they were lost; nothing to do if the subset is intended")]


def ground_truth_pitfalls(gt: Trajectory, times: int | None) -> list[Pitfall]:
    """``repeated-pose`` when two consecutive ground-truth poses are identical to the last digit, and
    ``pose-count`` when the sequence's ``times.txt`` holds ``times`` entries for another number of poses."""
    found = []
    if len(gt) > 1 and gt.is_dense:
        same = np.flatnonzero((gt.poses[1:] == gt.poses[:-1]).all(axis=(1, 2)))
        if len(same):
            found.append(Pitfall("repeated-pose", f"ground-truth line {int(same[0]) + 2} repeats line {int(same[0]) + 1} "
                                 f"exactly ({len(same)} such line{'s' * (len(same) > 1)}): a duplicated line shifts "
                                 "every later pose by a frame", "remove the duplicate if the sensor did not stand still"))
        if times is not None and times != len(gt):
            found.append(Pitfall("pose-count", f"the ground truth has {len(gt)} poses, times.txt {times} times",
                                 "check both files: a line added or lost shifts every later pose"))
    return found


def unscanned_pitfalls(gt_frames: np.ndarray, scan_frames: np.ndarray, estimated: np.ndarray) -> list[Pitfall]:
    """``unscanned-frames`` when the scans run without a gap from the ground truth's first frame
    but stop before its last (a truncated or still growing sequence), and the ``estimated`` frames
    reach the last scan (a ``--frames`` range that stops earlier asks for no more). Scans that
    skip frames are the ``gaps`` warning's."""
    if not len(scan_frames) or not len(estimated) or not len(gt_frames):
        return []
    last = int(scan_frames[-1])
    dense = last - int(scan_frames[0]) + 1 == len(scan_frames)
    after = gt_frames[gt_frames > last]
    if not (dense and scan_frames[0] == gt_frames[0] and len(after) and estimated[-1] >= last):
        return []
    return [Pitfall("unscanned-frames", f"the scans end at frame {last}, the ground truth goes on to frame "
                    f"{int(gt_frames[-1])}: {len(after)} pose{'s' * (len(after) > 1)} without a scan, not scored",
                    "add the missing scans if they were lost, or wait until the sequence is completely written; "
                    "nothing to do if the subset is intended")]


def simulation_pitfalls(complete: bool | None) -> list[Pitfall]:
    """``incomplete-simulation`` when a simulated sequence's ``simulation.json`` says ``complete: false``
    (``None``: not a simulated sequence)."""
    if complete is None or complete:
        return []
    return [Pitfall("incomplete-simulation", "simulate has not finished this sequence (simulation.json says it is "
                    "incomplete): it is still writing, or was interrupted, and its scans may be missing",
                    "wait for simulate to end, or run the same simulate command again to complete it")]
