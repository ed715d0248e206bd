"""Writing a simulated sequence in the KITTI odometry layout, resumably, with worker processes.

::

    OUT/sequences/NN/velodyne/FFFFFF.bin   float32 x y z reflectance (velodyne frame)
    OUT/sequences/NN/labels/FFFFFF.label   uint32 SemanticKITTI class | instance << 16
    OUT/sequences/NN/calib.txt             Tr (velodyne → camera-0)
    OUT/sequences/NN/times.txt             seconds, 1 / rate_hz apart
    OUT/sequences/NN/simulation.json       provenance and the configuration (a rerun must match it)
    OUT/poses/NN.txt                       camera-0 poses P_i = Tr Q_i Tr⁻¹

Every file is written atomically; a scan counts as done when its ``.bin`` and ``.label`` hold the
same number of points, so an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np

from kittiodom import kitti
from kittiodom.atomic import (
    claim_output_dir,
    discard_if_unused,
    mark_output_dir,
    output_kind,
    output_lock,
    remove_leftovers,
    write_json,
    write_text,
)
from kittiodom.calibration import DEFAULT_TR
from kittiodom.errors import InputError
from kittiodom.executor import Work, check_workers, results, scheduled
from kittiodom.labels import camera_to_lidar, lidar_to_camera
from kittiodom.provenance import header, read_header, sha256_file
from kittiodom.sim.config import SimConfig
from kittiodom.sim.drive import procedural_drive
from kittiodom.sim.world import World, build_world
from kittiodom.validate import MAX_AZIMUTH_STEPS, MAX_FRAMES, MAX_SEED, check_number

MANIFEST = "simulation.json"
OUTPUT_KIND = "simulate"
"""The ``kind`` of a simulated KITTI root (:func:`kittiodom.atomic.claim_output_dir`)."""
MANIFEST_VERSION = 2
"""Version 2 re-anchors the procedural drive at the first written frame (version 1 did not for
``--frames A:B`` with A > 0)."""
PROVENANCE_KIND = "kittiodom-simulate"
"""The ``kind`` of the provenance header in ``simulation.json`` (:func:`kittiodom.provenance.header`)."""
MAX_STEP = 8.0
"""Largest sensor displacement (m) between consecutive frames of a valid trajectory (290 km/h at 10 Hz)."""


def sequence_id(value: str | int) -> str:
    """Two-digit sequence id, or an :class:`InputError`."""
    text = str(value)
    if not re.fullmatch(r"\d{1,2}", text):
        raise InputError(f"invalid sequence id {text!r} (expected 00..99)")
    return f"{int(text):02d}"


def load_poses(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """Velodyne poses ``Q`` (n, 4, 4) of the written frames, relative to the first (``Q_0 = I``), and ``Tr``.

    Poses read from a file are inverted with general inverses (``kittiodom.labels``). Raises
    :class:`InputError` for an unreadable or implausible pose file, or a frame range outside it.
    """
    start, stop = (int(v) for v in config.frames)
    if start < 0 or stop <= start:
        raise InputError(f"invalid frame range {start}:{stop} (need 0 <= start < stop)")
    if stop - start > MAX_FRAMES:
        raise InputError(f"--frames {start}:{stop}: at most {MAX_FRAMES} frames a sequence, not {stop - start}")
    Tr = DEFAULT_TR if config.calib is None else kitti.read_tr(config.calib)
    if config.trajectory is None:
        Q = procedural_drive(stop, config.seed, config.sensor.rate_hz)[start:stop]
        return np.linalg.inv(Q[0]) @ Q, Tr
    return _trajectory_poses(Path(config.trajectory), start, stop, Tr), Tr


def _trajectory_poses(path: Path, start: int, stop: int, Tr: np.ndarray) -> np.ndarray:
    """Velodyne poses of frames ``start:stop`` of a camera pose file, checked, with ``Q_0 = I``."""
    traj = kitti.read_poses(path)
    frames = traj.frames
    if stop > frames[-1] + 1 or start < frames[0]:
        raise InputError(f"frame range {start}:{stop} is outside the trajectory (frames {frames[0]}:{frames[-1] + 1})",
                         path)
    sel = (frames >= start) & (frames < stop)
    if sel.sum() != stop - start:
        raise InputError(f"the trajectory lacks some of the frames {start}:{stop}", path)
    lines = np.flatnonzero(sel) + 1
    Q = camera_to_lidar(traj.poses[sel], Tr)
    step = np.linalg.norm(np.diff(Q[:, :3, 3], axis=0), axis=1)
    if len(step) and step.max() > MAX_STEP:
        i = int(np.argmax(step))
        raise InputError(
            f"not a valid trajectory: the sensor jumps {step[i]:.1f} m between frames (more than {MAX_STEP} m)",
            path, int(lines[i + 1]),
        )
    Q = np.linalg.inv(Q[0]) @ Q
    if np.any(Q[:, 2, 2] < 0.5):
        i = int(np.argmax(Q[:, 2, 2] < 0.5))
        raise InputError("not a valid trajectory: the sensor tilts more than 60° from its first pose "
                         "(wrong calib or not a KITTI pose file?)", path, int(lines[i]))
    return Q


INPUT_FILES = {"trajectory": "--trajectory", "calib": "--calib"}
"""The configuration's input files, whose content checksums the manifest records (``NAME_sha256``)."""


def _manifest(config: SimConfig) -> dict:
    """What a rerun must match: the configuration and the checksums of its input files (a file
    edited since, at the same path, would mix scans along the old poses with the new ones)."""
    recorded = config.to_dict()
    for name in INPUT_FILES:
        path = getattr(config, name)
        if path is not None:
            recorded[f"{name}_sha256"] = sha256_file(path)
    return {"kittiodom_simulate": MANIFEST_VERSION, "config": recorded}


def _differences(recorded: dict, expected: dict) -> str:
    """The settings in which a recorded manifest differs from the expected one, for a message."""
    was = recorded.get("config") if isinstance(recorded.get("config"), dict) else {}
    names = []
    for key, value in expected["config"].items():
        if was.get(key) != value:
            option = INPUT_FILES.get(key.removesuffix("_sha256"))
            names.append(f"the content of {option} {expected['config'][key.removesuffix('_sha256')]}"
                         if key.endswith("_sha256") and option else key)
    return ", ".join(names) or "version"


def _same_output(recorded: dict, expected: dict) -> bool:
    """True if a recorded manifest describes the files of the ``expected`` one (:func:`_manifest`)."""
    return {k: recorded.get(k) for k in expected} == expected


def _foreign_entries(out_root: Path) -> list[str]:
    """Names in ``out_root`` other than the KITTI layout's ``poses/`` and ``sequences/`` (hidden ones aside)."""
    return sorted(p.name for p in out_root.iterdir() if p.name not in ("poses", "sequences") and not p.name.startswith("."))


def _check_out(out_root: Path, seq: str, config: SimConfig) -> bool:
    """Check that ``out_root`` is empty, or a simulated KITTI root (marked by ``simulate``) without
    sequence ``seq`` or holding this very simulation of it; True if that simulation is complete."""
    if out_root.is_dir() and (other := _foreign_entries(out_root)):
        raise InputError(f"output folder holds something else ({', '.join(other[:3])}); use an empty folder",
                         out_root)
    if not claim_output_dir(out_root, OUTPUT_KIND, inputs=[config.trajectory, config.calib]):
        return False
    seq_dir = out_root / "sequences" / seq
    manifest = seq_dir / MANIFEST
    if manifest.is_file():
        try:
            recorded = json.loads(manifest.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"unreadable simulation manifest ({exc})", manifest) from None
        try:
            read_header(recorded, manifest)
        except InputError:
            raise InputError("written by an older kittiodom (no provenance header); use a fresh --out",
                             manifest) from None
        expected = _manifest(config)
        if not _same_output(recorded, expected):
            raise InputError(
                f"folder holds a simulation with another configuration (differs in: {_differences(recorded, expected)}); "
                "use another --out or --sequence-id",
                manifest,
            )
        return bool(recorded.get("complete"))
    if seq_dir.exists() and any(seq_dir.iterdir()):
        raise InputError(f"sequence {seq} already exists and was not written by 'simulate'", seq_dir)
    if (out_root / "poses" / f"{seq}.txt").exists():
        raise InputError(f"poses/{seq}.txt already exists and was not written by 'simulate'", out_root)
    return False


def _write_if_changed(path: Path, text: str) -> None:
    """Write ``text`` atomically unless ``path`` already holds it (a resumed run keeps its files)."""
    try:
        if path.read_text() == text:
            return
    except (FileNotFoundError, UnicodeDecodeError):
        pass
    write_text(path, text)


def _done(seq_dir: Path, k: int) -> bool:
    bin_, lab = seq_dir / "velodyne" / f"{k:06d}.bin", seq_dir / "labels" / f"{k:06d}.label"
    try:
        nb, nl = bin_.stat().st_size, lab.stat().st_size
    except FileNotFoundError:
        return False
    return nb % 16 == 0 and nb // 16 == nl // 4 and nl % 4 == 0


SCANS_PER_TASK = 4
"""Scans written by one Dask task of ``simulate``."""
_WORKER: dict = {}  # per worker process: what init_worker set up


def init_worker(world: World, config: SimConfig, seq_dir: str | Path, Q: np.ndarray) -> None:
    """Worker initializer: the scanner of ``world`` and where and when the scans of ``Q`` go."""
    from kittiodom.sim.scanner import Scanner

    _WORKER.clear()
    _WORKER.update(scanner=Scanner(world, config.sensor, config.seed), seq_dir=Path(seq_dir), Q=Q,
                   rate=config.sensor.rate_hz)


def write_scan(k: int) -> int:
    """Worker task: write the scan and labels of frame ``k`` (each file atomically); returns its point count."""
    w = _WORKER
    points, labels = w["scanner"].scan(k, w["Q"][k], k / w["rate"])
    kitti.write_label(w["seq_dir"] / "labels" / f"{k:06d}.label", labels)
    kitti.write_scan(w["seq_dir"] / "velodyne" / f"{k:06d}.bin", points)
    return len(points)


def prepare_world(config: SimConfig) -> tuple[np.ndarray, np.ndarray, World]:
    """Validated poses ``Q`` (velodyne, relative to the first written frame), ``Tr`` and the world."""
    Q, Tr = load_poses(config)
    world = build_world(Q, len(Q) / config.sensor.rate_hz, config.seed, config.world, config.sensor)
    return Q, Tr, world


def simulate(out_root: str | Path, config: SimConfig, workers: int = 1, progress: bool = True,
             scheduler: str | None = None) -> Path:
    """Simulate ``config`` into the KITTI layout under ``out_root``; returns the sequence folder.

    Resumes an interrupted run, does nothing for a complete one, and raises :class:`InputError`
    (before writing anything) for bad input or a folder holding something else. One run at a
    time writes ``out_root`` (:func:`kittiodom.atomic.output_lock`). ``scheduler`` (a Dask
    scheduler address or ``local:N``, :mod:`kittiodom.executor`) writes the scans on its workers
    instead of ``workers`` local processes.
    """
    check_number("--seed", config.seed, 0, MAX_SEED, integer=True)
    check_workers(workers)
    check_number("--azimuth-steps", config.sensor.azimuth_steps, 16, MAX_AZIMUTH_STEPS, integer=True)
    with output_lock(Path(out_root), "--out"), discard_if_unused(out_root, _is_bookkeeping):
        full = Path(out_root).resolve()
        seen = next(p for p in (full, *full.parents) if p.is_dir())
        with scheduled(scheduler, {"--out (write)": (seen, "dir")}) as client:
            return _simulate(Path(out_root), config, workers, progress, client)


def _is_bookkeeping(path: Path) -> bool:
    """Files a failed first run may leave that hold no simulated scan (removed with the folder it made)."""
    return path.name in (MANIFEST, "calib.txt", "times.txt") or path.parent.name == "poses"


def _simulate(out_root: Path, config: SimConfig, workers: int, progress: bool, client) -> Path:
    seq = sequence_id(config.sequence_id)
    config = dataclasses.replace(config, sequence_id=seq, frames=tuple(int(f) for f in config.frames))
    seq_dir = out_root / "sequences" / seq
    Q, Tr = load_poses(config)
    complete = _check_out(out_root, seq, config)
    for folder in (seq_dir, seq_dir / "velodyne", seq_dir / "labels", out_root / "poses"):
        remove_leftovers(folder)  # a killed run's temporary files (under the output lock: none is a live run's)
    if complete:
        n = len(Q)
        if all(_done(seq_dir, k) for k in range(n)):
            return seq_dir
    manifest = {"provenance": header(PROVENANCE_KIND), **_manifest(config)}
    seq_dir.mkdir(parents=True, exist_ok=True)
    if output_kind(out_root) != OUTPUT_KIND:
        mark_output_dir(out_root, OUTPUT_KIND)
    write_json(seq_dir / MANIFEST, {**manifest, "complete": False})
    _write_if_changed(seq_dir / "calib.txt", kitti.format_calib(Tr))
    times = np.arange(len(Q)) / config.sensor.rate_hz
    _write_if_changed(seq_dir / "times.txt", "".join(f"{t:e}\n" for t in times))
    _write_if_changed(out_root / "poses" / f"{seq}.txt", kitti.format_poses(lidar_to_camera(Q, Tr)))
    (seq_dir / "velodyne").mkdir(exist_ok=True)
    (seq_dir / "labels").mkdir(exist_ok=True)
    todo = [k for k in range(len(Q)) if not _done(seq_dir, k)]
    if todo:
        world = build_world(Q, len(Q) / config.sensor.rate_hz, config.seed, config.world, config.sensor)
        # forkserver: workers fork from a clean server process (forking a process whose Embree/TBB
        # threads already run is unsafe); the server imports the scanner once
        work = Work(write_scan, init_worker, (world, config, seq_dir.resolve() if client else seq_dir, Q))
        try:
            with results(work, todo, workers, desc=f"simulate {seq_dir.name}", unit="scan", progress=progress,
                         client=client, per_task=SCANS_PER_TASK, start="forkserver",
                         preload=["kittiodom.sim.scanner"]) as written:
                for _ in written:
                    pass
        finally:
            _WORKER.clear()  # the serial run's scanner
    write_json(seq_dir / MANIFEST, {**manifest, "complete": True})
    return seq_dir
