"""The ``prepare`` pipeline: sample frames, label and rebalance pairs, write HDF5 shards (``docs/prepare.md``).

>>> from kittiodom.prepare import PrepareRequest, prepare
>>> manifest = prepare(PrepareRequest(dataset="KITTI_ROOT", out="SHARDS_DIR", sequences=["00-08"]))

Steps: :func:`plan_sequence` checks a sequence's files and lists its frames; :func:`sample_frames`
samples them (in worker processes) into frame shards, reusing complete unchanged ones;
:func:`consecutive_pairs` labels the pairs; :func:`prepare` rebalances them and writes the index
and, last, the manifest. h5py, Patchwork++ and fpsample are imported only where they are used.
"""

from __future__ import annotations

import datetime
import hashlib
import itertools
import json
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kittiodom.atomic import claim_output_dir, discard_if_unused, mark_output_dir, output_kind, output_lock
from kittiodom.dataset import Sequence, parse_sequences
from kittiodom.errors import InputError, KittiodomError
from kittiodom.executor import Work, as_completed_results, check_workers, results, scheduled, submit_chunks
from kittiodom.folder_dataset import PREFIX, FolderDataset, dataset_root, open_dataset, scan_size_problem, select_sequences
from kittiodom.labels import camera_to_lidar, frame_to_frame
from kittiodom.provenance import current_command, invoked_as_kittiodom, sha256_file, sha256_json
from kittiodom.rebalance import PAPER_COUNTS, RebalanceConfig, Rebalancing, rebalance
from kittiodom.sampling import SamplingConfig, frame_seed
from kittiodom.shards import FORMAT, FRAMES_DIR, INDEX, MANIFEST, Storage, write_index, write_manifest
from kittiodom.validate import MAX_SEED, check_number

FPS_SEED = "numpy.random.default_rng(kittiodom.sampling.frame_seed(seed, frame)) = ([seed, frame])"
"""How a frame's FPS start points are seeded (recorded in the manifest and in each shard's key)."""


OUTPUT_KIND = "prepare"
"""The ``kind`` of a shards folder (:func:`kittiodom.atomic.claim_output_dir`)."""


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


def _earlier_output(out: Path) -> bool:
    """A shards folder written before output folders were marked: its manifest is a prepare manifest,
    or (a run interrupted before writing it) it holds only ``frames/`` with frame shards and ``index.h5``."""
    if (out / MANIFEST).exists():
        try:
            manifest = json.loads((out / MANIFEST).read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            return False
        return isinstance(manifest, dict) and manifest.get("format") == FORMAT
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    frames = out / FRAMES_DIR
    if not names <= {FRAMES_DIR, INDEX} or not frames.is_dir():
        return False
    from kittiodom.shards import is_frame_shard

    return all(is_frame_shard(p) for p in frames.iterdir() if not p.name.startswith("."))


def _bad(skipped: list[dict], skip_bad: bool, seq: str, frame: int, path: Path, reason: str, where=None) -> None:
    """Raise for a bad frame, or record it as skipped with ``--skip-bad``."""
    if not skip_bad:
        raise InputError(reason + " (use --skip-bad to skip it)", where if where is not None else path)
    skipped.append({"sequence": seq, "frame": int(frame), "file": str(path), "reason": reason})


def plan_sequence(seq: Sequence, request: PrepareRequest, skipped: list[dict]) -> SequencePlan:
    """Check one sequence's files (poses, calib, scan sizes) and list the frames to prepare."""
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
    if request.dry_run:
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
            _bad(skipped, request.skip_bad, seq.id, f, seq.scan_file(f),
                 f"scan missing for posed frame {f} ({len(posed)} poses, {len(scans)} scans)")
        for f in extra:
            _bad(skipped, request.skip_bad, seq.id, f, seq.scan_file(f),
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
            _bad(skipped, request.skip_bad, seq.id, f, path, problem)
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


# Worker processes (spawned): the sampling configuration is set once per process.
_WORKER_CONFIG: SamplingConfig | None = None


def init_worker(config_dict: dict) -> None:
    """Worker initializer: the sampling configuration (:meth:`SamplingConfig.to_dict`) of every frame."""
    global _WORKER_CONFIG
    _WORKER_CONFIG = SamplingConfig.from_dict(config_dict)


def sample_one(task: tuple[str, list[int]]):
    """Worker task: read and sample one scan ``(path, seed)``; returns ``("ok", nonground, ground,
    counts)`` or ``("error", message)``."""
    from kittiodom.folder_dataset import read_points
    from kittiodom.sampling import sample_frame

    path, seed = task
    try:
        sampled = sample_frame(read_points(path), _WORKER_CONFIG, seed)
    except KittiodomError as exc:
        message = str(exc)
        return ("error", message if message.startswith(str(path)) else f"{path}: {message}")
    return ("ok", sampled.nonground, sampled.ground, sampled.counts)


def _unit_key(config_dict: dict, request: PrepareRequest, storage: Storage, plan: SequencePlan,
              frames: list[int]) -> str:
    """Digest of everything a frame shard's content depends on (a shard is reused only if it matches)."""
    payload = {
        "sampling": config_dict,
        "seed": request.seed,
        "fps_seed": FPS_SEED,
        "storage": {k: v for k, v in storage.to_dict().items() if k != "max_shard_mb"},
        "sequence": plan.id,
        "frames": [[f, plan.sizes[f], plan.mtimes[f]] for f in frames],
    }
    # sha256_json is the digest of json.dumps(payload, sort_keys=True) that earlier versions wrote
    # into the shards (the same digest: the payload holds strings, ints, bools and finite floats)
    return sha256_json(payload)


@dataclass
class _Unit:
    """One frame shard to write or reuse."""

    plan: SequencePlan
    frames: list[int]
    name: str
    key: str
    header: dict | None  # of the complete shard: {"frame", "counts", "skipped"}; None while to do


@dataclass
class ShardJob:
    """What writing one frame shard needs, as plain values (it travels to Dask workers)."""

    path: str
    sequence: str
    frames: list[int]
    scans: list[str]
    sizes: list[int]
    mtimes: list[int]
    key: str


def write_shard(job: ShardJob, results: Iterable, config: SamplingConfig, storage: Storage,
                skip_bad: bool) -> dict:
    """Write the frame shard of ``job`` from its frames' :func:`sample_one` results (in frame
    order); returns its header ``{"frame", "counts", "skipped"}``. A frame that failed raises
    :class:`InputError`, or is recorded as skipped with ``skip_bad``."""
    from kittiodom.shards import write_frame_shard

    n = len(job.frames)
    ng = np.empty((n, config.nonground, 3), np.float32)
    g = np.empty((n, config.ground, 3), np.float32)
    counts = np.empty((n, 5), np.int32)
    kept: list[int] = []
    rows: list[int] = []
    unit_skipped: list[dict] = []
    for i, (f, result) in enumerate(zip(job.frames, results, strict=True)):
        if result[0] == "error":
            if not skip_bad:
                raise InputError(result[1] + " (use --skip-bad to skip it)")  # the message names the scan
            unit_skipped.append({"sequence": job.sequence, "frame": f, "file": job.scans[i], "reason": result[1]})
            continue
        row = len(kept)
        ng[row], g[row], counts[row] = result[1], result[2], result[3]
        kept.append(f)
        rows.append(i)
    k = len(kept)
    write_frame_shard(
        job.path, job.sequence, np.array(kept, np.int32), ng[:k], g[:k], counts[:k],
        np.array([job.sizes[i] for i in rows], np.int64), np.array([job.mtimes[i] for i in rows], np.int64),
        job.key, unit_skipped, storage,
    )
    return {"frame": np.array(kept), "counts": counts[:k], "skipped": unit_skipped}


FRAMES_PER_TASK = 8
"""Frames sampled by one Dask task of ``prepare`` (a shard is assembled from its frames' tasks)."""


def write_shard_task(job: ShardJob, config_dict: dict, storage: Storage, skip_bad: bool, *chunks: list):
    """Dask worker: write the frame shard of ``job`` (atomically) from its frames' sampled chunks;
    returns its header, or ``("error", message, path)`` for a bad frame without ``skip_bad``."""
    try:
        return write_shard(job, itertools.chain.from_iterable(chunks), SamplingConfig.from_dict(config_dict),
                           storage, skip_bad)
    except InputError as exc:
        return ("error", str(exc), job.path)


def _sample_on_dask(client, jobs: list[ShardJob], tasks: list[tuple[str, list[int]]], config: SamplingConfig,
                    storage: Storage, request: PrepareRequest) -> list[dict]:
    """Sample the frames of ``jobs`` (their ``tasks``, in order) on the cluster and write one shard
    per job on the workers; returns the shard headers in job order (see :func:`write_shard_task`)."""
    import uuid

    config_dict = config.to_dict()
    work, token = Work(sample_one, init_worker), uuid.uuid4().hex
    initargs = tuple(client.scatter([config_dict], broadcast=True))
    futures, writers, parts = [], [], {}
    at = 0
    for job in jobs:
        chunks = submit_chunks(client, work, tasks[at : at + len(job.frames)], FRAMES_PER_TASK, token, initargs)
        at += len(job.frames)
        futures += chunks
        writers.append(len(futures))
        parts[len(futures)] = chunks
        futures.append(client.submit(write_shard_task, job, config_dict, storage, request.skip_bad, *chunks,
                                     pure=False))
    headers: dict[int, dict] = {}
    position = {f: i for i, f in enumerate(writers)}
    for i, future in as_completed_results(futures, "prepare", "task", show=request.progress):
        if i not in position:
            continue
        result = future.result()
        if isinstance(result, tuple):
            raise KittiodomError(result[1])  # the InputError's message, which names the scan
        headers[position[i]] = result
        for f in parts.pop(i):  # the sampled frames are in the shard now: free the workers' memory
            f.release()
    return [headers[i] for i in range(len(jobs))]


def sample_frames(plans: list[SequencePlan], config: SamplingConfig, request: PrepareRequest,
                  skipped: list[dict], client=None) -> tuple[list[str], dict, Storage]:
    """Write (or reuse, when complete and unchanged) the frame shards.

    With a ``distributed.Client`` the frames are sampled and the shards written by its workers
    (:func:`_sample_on_dask`); otherwise in ``request.workers`` processes.

    Returns the shard names, the frame table (columns ``sequence, frame, shard, row, repeated,
    counts``) and the storage settings; frames that fail to sample are added to ``skipped``
    (with ``skip_bad``) or raise :class:`InputError`.
    """
    from kittiodom.shards import is_frame_shard, read_shard_header, shard_name

    storage = Storage(compression=request.compression, level=4 if request.compression == "gzip" else None,
                      max_shard_mb=request.max_shard_mb)
    per_shard = storage.frames_per_shard(config.total)
    config_dict = config.to_dict()
    frames_dir = Path(request.out) / FRAMES_DIR
    frames_dir.mkdir(parents=True, exist_ok=True)
    for stale in frames_dir.glob(".*.tmp-*"):
        stale.unlink(missing_ok=True)

    units: list[_Unit] = []
    for plan in plans:
        for start in range(0, len(plan.frames), per_shard):
            frames = plan.frames[start : start + per_shard]
            name = shard_name(plan.id, frames[0])
            key = _unit_key(config_dict, request, storage, plan, frames)
            header = read_shard_header(frames_dir / name) if (frames_dir / name).is_file() else None
            usable = header is not None and header["key"] == key and (request.skip_bad or not header["skipped"])
            units.append(_Unit(plan, frames, name, key, header if usable else None))

    todo = [u for u in units if u.header is None]
    tasks = [(str(u.plan.seq.scan_file(f)), frame_seed(request.seed, f)) for u in todo for f in u.frames]
    reused = sum(len(u.frames) for u in units if u.header is not None)
    if reused:
        print(f"resuming: {reused} frames already prepared, {len(tasks)} to go", file=sys.stderr)

    jobs = [ShardJob(str((frames_dir / u.name).resolve()), u.plan.id, u.frames,
                      [str(u.plan.seq.scan_file(f)) for f in u.frames], [u.plan.sizes[f] for f in u.frames],
                      [u.plan.mtimes[f] for f in u.frames], u.key) for u in todo]
    if client is not None:
        for unit, header in zip(todo, _sample_on_dask(client, jobs, tasks, config, storage, request), strict=True):
            unit.header = header
        for stale in frames_dir.glob(".*.tmp-*"):  # left by a task whose worker died while writing
            stale.unlink(missing_ok=True)
        todo = jobs = []
    work = Work(sample_one, init_worker, (config_dict,))
    with results(work, tasks if jobs else [], request.workers, desc="prepare", unit="frame",
                 progress=request.progress, chunksize=4) as sampled:
        for unit, job in zip(todo, jobs, strict=True):
            unit.header = write_shard(job, itertools.islice(sampled, len(job.frames)), config, storage,
                                      request.skip_bad)

    names = [u.name for u in units]
    for old in frames_dir.glob("*.h5"):
        if old.name not in names and is_frame_shard(old):  # a stale shard; any other file is left alone
            old.unlink()
    table: dict[str, list] = {"sequence": [], "frame": [], "shard": [], "row": [], "repeated": [], "counts": []}
    for i, unit in enumerate(units):
        skipped.extend(unit.header["skipped"])
        kept = [int(f) for f in unit.header["frame"]]
        unique = unit.header["counts"][:, 3:5] if kept else np.zeros((0, 2), np.int32)
        repeated = (unique[:, 0] < config.nonground) | (unique[:, 1] < config.ground)
        for row, f in enumerate(kept):
            table["sequence"].append(unit.plan.id)
            table["frame"].append(f)
            table["shard"].append(i)
            table["row"].append(row)
            table["repeated"].append(bool(repeated[row]))
            table["counts"].append(unit.header["counts"][row])
    return names, table, storage


@dataclass
class Pairs:
    """Consecutive pairs ``(f, f+1)`` of kept frames, in sequence order (P rows)."""

    sequence: list[str]
    source: np.ndarray
    """(P,) int64 source frame indices; the target is ``source + 1``."""
    T: np.ndarray
    """(P, 4, 4) float64 velodyne labels ``T_{f,f+1}``; NaN without ground truth."""
    labelled: np.ndarray
    """(P,) bool."""

    @property
    def target(self) -> np.ndarray:
        return self.source + 1


def consecutive_pairs(plans: list[SequencePlan], kept: dict[str, list[int]]) -> Pairs:
    """Pairs ``(f, f+1)`` whose frames are both kept; labels are rows of each plan's ``frame_to_frame``."""
    seqs: list[str] = []
    src, T, labelled = [], [], []
    for plan in plans:
        frames = np.asarray(kept.get(plan.id, []), dtype=np.int64)
        first = frames[np.isin(frames + 1, frames)]
        seqs += [plan.id] * len(first)
        src.append(first)
        if plan.has_poses:
            # kept frames are posed and the posed frames strictly increase, so f + 1 is the next row
            T.append(plan.labels[np.searchsorted(plan.posed_frames, first)])
        else:
            T.append(np.full((len(first), 4, 4), np.nan))
        labelled.append(np.full(len(first), plan.has_poses))
    return Pairs(seqs, _concat(src, 0, np.int64), _concat(T, (0, 4, 4), np.float64), _concat(labelled, 0, bool))


def _concat(parts: list[np.ndarray], empty_shape, dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(empty_shape, dtype)


def _label_stats(vectors: np.ndarray, rows: np.ndarray, seqs: list[str]) -> dict:
    """Mean and population std of the 6-vectors of ``rows`` (identity statistics when there are none)."""
    if not rows.any():
        return {"mean": [0.0] * 6, "std": [1.0] * 6, "pairs": 0, "sequences": []}
    return {
        "mean": vectors[rows].mean(axis=0).tolist(),
        "std": vectors[rows].std(axis=0).tolist(),
        "pairs": int(rows.sum()),
        "sequences": sorted({s for s, r in zip(seqs, rows, strict=True) if r}),
    }


def prepare(request: PrepareRequest) -> dict:
    """Prepare shards as ``request`` says (see :func:`_prepare`), one run at a time per ``--out``."""
    with output_lock(Path(request.out), "--out"), discard_if_unused(request.out):
        check_workers(request.workers, request.scheduler)
        if request.dry_run:
            return _prepare(request)
        out = Path(request.out).resolve()
        shared = {"--dataset": (dataset_root(request.dataset), "dir"),
                  "--out (write)": (out if out.is_dir() else out.parent, "dir")}
        with scheduled(request.scheduler, shared) as client:
            return _prepare(request, client)


def _prepare(request: PrepareRequest, client=None) -> dict:
    """Run the whole preparation; returns the manifest written (last) to ``OUT/manifest.json``.

    Raises :class:`InputError` for bad input, and for an ``OUT`` that is not a shards folder
    (:func:`kittiodom.atomic.claim_output_dir`: nothing of anyone else's is deleted or replaced);
    an interrupted or changed run resumes, reusing every complete frame shard whose inputs are
    unchanged.
    """
    from kittiodom import __version__
    from kittiodom.transforms import to_vector

    check_number("--crop", request.crop, 0.01, 1000.0)
    config = SamplingConfig.parse(request.sampling, crop=request.crop)
    rebalance_config = RebalanceConfig(request.a, request.D, request.identity_probability, request.rule)
    check_number("--seed", request.seed, 0, MAX_SEED, integer=True)
    check_number("--max-shard-mb", request.max_shard_mb, 0.001, 65536.0)
    for name, value in (("--a", request.a), ("--D", request.D), ("--identity-probability", request.identity_probability)):
        check_number(name, value)
    dataset = open_dataset(request.dataset)
    folder = isinstance(dataset, FolderDataset)
    sequences = select_sequences(dataset, request.sequences if request.sequences or folder else ["00-08"])
    train = set(parse_sequences(request.train_sequences))
    out = Path(request.out)
    claim_output_dir(out, OUTPUT_KIND, legacy=_earlier_output)

    skipped: list[dict] = []
    plans = [plan_sequence(dataset.sequence(s), request, skipped) for s in sequences]
    out.mkdir(parents=True, exist_ok=True)
    if output_kind(out) != OUTPUT_KIND:
        mark_output_dir(out, OUTPUT_KIND)
    if not request.dry_run:
        # The manifest is the commit point: remove it while shards may change.
        (out / MANIFEST).unlink(missing_ok=True)
        shard_names, frame_table, storage = sample_frames(plans, config, request, skipped, client)
        kept: dict[str, list[int]] = {}
        for s, f in zip(frame_table["sequence"], frame_table["frame"], strict=True):
            kept.setdefault(s, []).append(f)
    else:
        shard_names, frame_table, storage = [], None, None
        kept = {plan.id: plan.frames for plan in plans}

    pairs = consecutive_pairs(plans, kept)
    seqs, T, labelled = pairs.sequence, pairs.T, pairs.labelled
    n = len(T)
    vectors = np.full((n, 6), np.nan)
    if labelled.any():
        vectors[labelled] = to_vector(T[labelled])
    is_train = np.array([s in train for s in seqs], bool) & labelled
    label_stats = _label_stats(vectors, is_train if is_train.any() else labelled, seqs)

    rot_copies = np.zeros(n, np.int64)
    trans_copies = np.zeros(n, np.int64)
    both = np.zeros(n, bool)
    identity_of = np.zeros(n, bool)
    repeats = np.ones(n, np.int64)
    reb: Rebalancing | None = None
    if request.augment and is_train.any():
        reb = rebalance(T[is_train], rebalance_config, seed=request.seed)
        rot_copies[is_train] = reb.rotation_copies
        trans_copies[is_train] = reb.translation_copies
        both[is_train] = reb.both
        identity_of[is_train] = reb.identity
        repeats[is_train] = reb.repeats
    n_identity = int(identity_of.sum())
    zero = {"rotation": 0, "translation": 0, "both": 0, "identity": 0}

    manifest = {
        "format": FORMAT,
        "kittiodom_version": __version__,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": current_command()[1:] if invoked_as_kittiodom() else None,  # the arguments after "kittiodom"
        "dry_run": request.dry_run,
        "dataset": f"{PREFIX}{dataset.root.resolve()}" if folder else str(Path(request.dataset).resolve()),
        "label_frame": "velodyne",
        "label_convention": "T_{i,i+1} = Q_{i+1}^-1 Q_i maps frame-i points into frame i+1; camera: Tr T Tr^-1",
        "vector": ["alpha", "beta", "gamma", "tx", "ty", "tz"],
        "sampling": {
            **config.to_dict(),
            "fps": "fpsample.bucket_fps_kdline_sampling",
            "fps_seed": FPS_SEED,
            "ground_segmentation": "pypatchworkpp.patchworkpp (fresh instance per frame)",
            "too_few_points": "all points in FPS order, repeated cyclically; counts in frames/counts",
        },
        "seed": request.seed,
        "skip_bad": request.skip_bad,
        "rebalancing": {
            "enabled": request.augment,
            "rule": rebalance_config.rule,
            "a": rebalance_config.a,
            "D": rebalance_config.D,
            "identity_probability": rebalance_config.identity_probability,
            "train_sequences": sorted(train),
            "rotation": {"mean": reb.rotation_stats[0], "std": reb.rotation_stats[1]} if reb else None,
            "translation": {"mean": reb.translation_stats[0], "std": reb.translation_stats[1]} if reb else None,
        },
        "augmentation": reb.counts() if reb else dict(zero),
        "augmentation_pairs": reb.pair_counts() if reb else dict(zero),
        "paper_augmentation": PAPER_COUNTS,
        "label_stats": label_stats,
        "counts": {
            "sequences": len(plans),
            "frames": sum(len(v) for v in kept.values()),
            "pairs": n + n_identity,
            "consecutive_pairs": n,
            "labelled_pairs": int(labelled.sum()),
            "identity_pairs": n_identity,
            "epoch_pairs": int(repeats.sum()) + n_identity,
            "repeated_frames": int(sum(frame_table["repeated"])) if frame_table else 0,
            "skipped_frames": len(skipped),
        },
        "skipped": skipped,
        "sequences": {
            plan.id: {
                "has_poses": plan.has_poses,
                "frames": len(kept.get(plan.id, [])),
                "pairs": sum(1 for s in seqs if s == plan.id),
                "train": plan.id in train,
                "Tr": plan.Tr.tolist() if plan.Tr is not None else None,
                "sources": plan.sources,
            }
            for plan in plans
        },
        "storage": storage.to_dict() if storage else None,
        "shards": shard_names,
    }
    if not request.dry_run:
        manifest["shard_bytes"] = {name: (out / FRAMES_DIR / name).stat().st_size for name in shard_names}
        id_idx = np.flatnonzero(identity_of)
        _write_index(out / INDEX, shard_names, frame_table, pairs, vectors, {
            "identity_of": id_idx, "both": both, "rotation_copies": rot_copies,
            "translation_copies": trans_copies, "repeats": repeats,
        })
    write_manifest(out, manifest)
    return manifest


def _write_index(path: Path, shard_names: list[str], frame_table: dict, pairs: Pairs, vectors: np.ndarray,
                 rebalanced: dict) -> None:
    """``index.h5``: the frame table, then the consecutive pairs followed by the identity pairs."""
    id_idx = rebalanced["identity_of"]
    n, n_identity = len(pairs.T), len(id_idx)
    pair_seq = list(pairs.sequence) + [pairs.sequence[i] for i in id_idx]
    pair_src = np.concatenate([pairs.source, pairs.source[id_idx]])
    pair_dst = np.concatenate([pairs.target, pairs.source[id_idx]])
    row_of = {(s, f): k for k, (s, f) in enumerate(zip(frame_table["sequence"], frame_table["frame"], strict=True))}

    def extra(values: np.ndarray, fill, dtype) -> np.ndarray:  # consecutive pairs' column + the identity pairs'
        return np.concatenate([values, np.full(n_identity, fill)]).astype(dtype)

    pair_columns = {
        "sequence": np.array(pair_seq, dtype="S2"),
        "source_frame": pair_src.astype(np.int32),
        "target_frame": pair_dst.astype(np.int32),
        "source": np.array([row_of[(s, int(f))] for s, f in zip(pair_seq, pair_src, strict=True)], np.int64),
        "target": np.array([row_of[(s, int(f))] for s, f in zip(pair_seq, pair_dst, strict=True)], np.int64),
        "T": np.concatenate([pairs.T, np.broadcast_to(np.eye(4), (n_identity, 4, 4))]),
        "vector": np.concatenate([vectors, np.zeros((n_identity, 6))]),
        "has_label": extra(pairs.labelled, True, bool),
        "identity": np.concatenate([np.zeros(n, bool), np.ones(n_identity, bool)]),
        "both": extra(rebalanced["both"], False, bool),
        "rotation_copies": extra(rebalanced["rotation_copies"], 0, np.int32),
        "translation_copies": extra(rebalanced["translation_copies"], 0, np.int32),
        "repeats": extra(rebalanced["repeats"], 1, np.int64),
    }
    frame_columns = {
        "sequence": np.array(frame_table["sequence"], dtype="S2"),
        "frame": np.array(frame_table["frame"], np.int32),
        "shard": np.array(frame_table["shard"], np.int32),
        "row": np.array(frame_table["row"], np.int32),
        "repeated": np.array(frame_table["repeated"], bool),
        "counts": np.array(frame_table["counts"], np.int32).reshape(-1, 5),
    }
    write_index(path, shard_names, frame_columns, pair_columns)


def summary(manifest: dict) -> str:
    """Counts, label statistics and the rebalancing counts beside the paper's (several lines)."""
    c = manifest["counts"]
    kind = "dry run: " if manifest["dry_run"] else ""
    lines = [f"{kind}{c['sequences']} sequences, {c['frames']} frames, {c['consecutive_pairs']} pairs "
             f"({c['labelled_pairs']} labelled), {c['identity_pairs']} identity pairs, "
             f"{c['epoch_pairs']} pairs per epoch"]
    if c["skipped_frames"]:
        lines.append(f"skipped {c['skipped_frames']} bad frames (listed in the manifest)")
    r = manifest["rebalancing"]
    if r["enabled"] and r["rotation"] is None:
        lines.append("rebalancing: no labelled pair of a training sequence, nothing to rebalance")
    elif r["enabled"]:
        lines.append(f"rebalancing: rule {r['rule']}, a = {r['a']:g}, D = {r['D']:g}, "
                     f"identity probability {r['identity_probability']:g}; rotation mu = {r['rotation']['mean']:.5f} "
                     f"rad, sigma = {r['rotation']['std']:.5f}; translation mu = {r['translation']['mean']:.4f} m, "
                     f"sigma = {r['translation']['std']:.4f}")
        lines.append(f"  {'rule':<12} {'added':>8} {'pairs':>8} {'paper (00-08)':>14}")
        for key in ("rotation", "translation", "both", "identity"):
            lines.append(f"  {key:<12} {manifest['augmentation'][key]:>8} {manifest['augmentation_pairs'][key]:>8} "
                         f"{'~' + str(manifest['paper_augmentation'][key]):>14}")
    s = manifest["label_stats"]
    lines.append("label mean " + " ".join(f"{v:+.4g}" for v in s["mean"])
                 + " | std " + " ".join(f"{v:.4g}" for v in s["std"]))
    return "\n".join(lines)
