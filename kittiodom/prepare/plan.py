"""What ``prepare`` is asked (:class:`PrepareRequest`) and step 1: check a sequence's files (poses, calib,
scan sizes) and list its frames (:func:`plan_sequence`)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kittiodom.dataset import Sequence
from kittiodom.errors import InputError
from kittiodom.folder_dataset import scan_size_problem
from kittiodom.labels import camera_to_lidar, frame_to_frame
from kittiodom.provenance import sha256_file


@dataclass
class PrepareRequest:
    """Everything :func:`prepare` needs; the ``kittiodom prepare`` flags map one to one."""

    dataset: str
    """KITTI odometry root (``poses/``, ``sequences/``) or ``folder:PATH`` (:mod:`kittiodom.folder_dataset`)."""
    out: str
    """Shards folder to write."""
    sequences: list[str] | str | None = None
    """``None``: 00-08 of a KITTI root, the one sequence of a scan folder."""
    sampling: str = "8k4k"
    augment: bool = False
    """Rebalance the training pairs and add identity pairs."""
    train_sequences: list[str] | str = "00-08"
    a: float = 0.75
    D: float = 4.0
    identity_probability: float = 0.1
    rule: str = "two-sided"
    crop: float = 50.0
    """Crop half-width, metres (velodyne ``|x|, |y| ≤ crop``)."""
    workers: int = 1
    seed: int = 0
    """Seed of the FPS start points (:func:`kittiodom.sampling.frame_seed`) and of the identity pairs."""
    dry_run: bool = False
    """Read poses only: labels, rebalancing and the manifest; no scan is read."""
    skip_bad: bool = False
    max_shard_mb: float = 256.0
    compression: str | None = None
    """``None``, ``"lzf"`` or ``"gzip"``."""
    progress: bool = True
    scheduler: str | None = None
    """Dask scheduler address or ``local:N`` (:mod:`kittiodom.executor`) instead of ``workers``."""


@dataclass
class SequencePlan:
    """One sequence's checked inputs: poses (velodyne), labels, and the frames to prepare."""

    seq: Sequence
    poses: np.ndarray | None = None
    """(N, 4, 4) velodyne poses ``Q_i`` of the posed frames, or None."""
    posed_frames: np.ndarray | None = None
    """(N,) strictly increasing frame indices of ``poses``."""
    labels: np.ndarray | None = None
    """(N-1, 4, 4) ``frame_to_frame(poses)``: row k maps frame ``posed_frames[k]`` into the next posed one."""
    Tr: np.ndarray | None = None
    frames: list[int] = field(default_factory=list)
    sizes: dict[int, int] = field(default_factory=dict)
    mtimes: dict[int, int] = field(default_factory=dict)
    sources: dict = field(default_factory=dict)

    @property
    def id(self) -> str:
        return self.seq.id

    @property
    def has_poses(self) -> bool:
        return self.poses is not None


def _file_info(path: Path, checksum: bool = True) -> dict | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    info = {"path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if checksum:
        info["sha256"] = sha256_file(path)
    return info


def _bad(skipped: list[dict], skip_bad: bool, seq: str, frame: int, path: Path, reason: str, where=None) -> None:
    """Raise for a bad frame, or record it as skipped with ``--skip-bad``."""
    if not skip_bad:
        raise InputError(reason + " (use --skip-bad to skip it)", where if where is not None else path)
    skipped.append({"sequence": seq, "frame": int(frame), "file": str(path), "reason": reason})


def plan_sequence(seq: Sequence, skipped: list[dict], dry_run: bool = False, skip_bad: bool = False) -> SequencePlan:
    """Check one sequence's files (poses, calib, scan sizes) and list the frames to prepare; bad
    frames raise :class:`InputError`, or are added to ``skipped`` with ``skip_bad``. ``dry_run``:
    the posed frames, no scan is looked at."""
    plan = SequencePlan(seq)
    if seq.has_poses:
        traj = seq.ground_truth
        plan.Tr = seq.Tr
        plan.poses = camera_to_lidar(traj.poses, plan.Tr)
        plan.posed_frames = np.asarray(traj.frames, dtype=np.int64)
        plan.labels = frame_to_frame(plan.poses)
        plan.sources["poses"] = _file_info(seq.poses_file)
    plan.sources["calib"] = _file_info(seq.calib_file)
    if plan.Tr is None and seq.calib_file.is_file():
        plan.Tr = seq.Tr
    if dry_run:
        plan.frames = [int(f) for f in plan.posed_frames] if plan.has_poses else []
        return plan
    scans = [int(f) for f in seq.scan_frames]
    scan_set = set(scans)
    if plan.has_poses:
        posed = [int(f) for f in plan.posed_frames]
        posed_set = set(posed)
        missing = [f for f in posed if f not in scan_set]
        extra = [f for f in scans if f not in posed_set]
        if missing and not scans:
            raise InputError(f"no scans for the {len(posed)} posed frames (expected {seq.velodyne_dir}/NNNNNN.bin)",
                             seq.velodyne_dir)
        for f in missing:
            _bad(skipped, skip_bad, seq.id, f, seq.scan_file(f),
                 f"scan missing for posed frame {f} ({len(posed)} poses, {len(scans)} scans)")
        for f in extra:
            _bad(skipped, skip_bad, seq.id, f, seq.scan_file(f),
                 f"poses and scans of different counts: {len(posed)} poses, {len(scans)} scans "
                 f"(frame {f} has a scan but no pose)", where=seq.poses_file)
        candidates = [f for f in posed if f in scan_set]
    else:
        if not scans:
            raise InputError(f"sequence {seq.id} has neither poses nor scans", seq.dir)
        candidates = scans
    digest = hashlib.sha256()
    total = latest = 0
    for f in candidates:
        path = seq.scan_file(f)
        st = path.stat()
        problem = scan_size_problem(path)
        if problem is not None:
            _bad(skipped, skip_bad, seq.id, f, path, problem)
            continue
        plan.frames.append(f)
        plan.sizes[f] = st.st_size
        plan.mtimes[f] = st.st_mtime_ns
        total += st.st_size
        latest = max(latest, st.st_mtime_ns)
        digest.update(f"{f} {st.st_size} {st.st_mtime_ns}\n".encode())
    plan.sources["scans"] = {
        "dir": str(seq.velodyne_dir),
        "count": len(plan.frames),
        "bytes": total,
        "latest_mtime_ns": latest,
        "sizes_mtimes_sha256": digest.hexdigest(),
    }
    return plan
