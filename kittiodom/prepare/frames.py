"""Step 2 of ``prepare``: sample the frames (in worker processes or on Dask) into frame shards,
reusing complete unchanged ones (:func:`sample_frames`)."""

from __future__ import annotations

import itertools
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kittiodom.atomic import remove_leftovers
from kittiodom.errors import InputError, KittiodomError
from kittiodom.executor import Work, as_completed_results, results, submit_chunks
from kittiodom.prepare.plan import PrepareRequest, SequencePlan
from kittiodom.provenance import sha256_json
from kittiodom.sampling import SamplingConfig, frame_seed
from kittiodom.shards import FRAMES_DIR, Storage

FPS_SEED = "numpy.random.default_rng(kittiodom.sampling.frame_seed(seed, frame)) = ([seed, frame])"
"""How a frame's FPS start points are seeded (recorded in the manifest and in each shard's key)."""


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
    from kittiodom.shards import is_frame_shard

    storage = Storage(compression=request.compression, level=4 if request.compression == "gzip" else None,
                      max_shard_mb=request.max_shard_mb)
    per_shard = storage.frames_per_shard(config.total)
    config_dict = config.to_dict()
    frames_dir = Path(request.out) / FRAMES_DIR
    frames_dir.mkdir(parents=True, exist_ok=True)
    remove_leftovers(frames_dir)  # a killed run's temporary shards (under the output lock: none is a live run's)

    units = _units(plans, per_shard, config_dict, request, storage, frames_dir)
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
        remove_leftovers(frames_dir)  # left by a task whose worker died while writing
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
    table = _frame_table(units, config)
    for unit in units:
        skipped.extend(unit.header["skipped"])
    return names, table, storage


def _units(plans: list[SequencePlan], per_shard: int, config_dict: dict, request: PrepareRequest, storage: Storage,
           frames_dir: Path) -> list[_Unit]:
    """The frame shards of ``plans``, ``per_shard`` frames each; one already complete with the same
    key (and without skipped frames, unless ``skip_bad``) carries its header and is reused."""
    from kittiodom.shards import read_shard_header, shard_name

    units: list[_Unit] = []
    for plan in plans:
        for start in range(0, len(plan.frames), per_shard):
            frames = plan.frames[start : start + per_shard]
            name = shard_name(plan.id, frames[0])
            key = _unit_key(config_dict, request, storage, plan, frames)
            header = read_shard_header(frames_dir / name) if (frames_dir / name).is_file() else None
            usable = header is not None and header["key"] == key and (request.skip_bad or not header["skipped"])
            units.append(_Unit(plan, frames, name, key, header if usable else None))
    return units


def _frame_table(units: list[_Unit], config: SamplingConfig) -> dict[str, list]:
    """The frame table of the written shards: one row per kept frame, in shard order."""
    table: dict[str, list] = {"sequence": [], "frame": [], "shard": [], "row": [], "repeated": [], "counts": []}
    for i, unit in enumerate(units):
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
    return table
