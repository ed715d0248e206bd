"""Dask (``dask.distributed``) as the executor of the data jobs: ``--scheduler ADDRESS`` or ``local:N``.

>>> from kittiodom.cluster import as_completed_results, connect
>>> with connect("local:2", {"--dataset": (Path("KITTI_ROOT"), "dir")}) as client:
...     futures = [client.submit(work, task, pure=False) for task in tasks]
...     for index, future in as_completed_results(futures, "prepare", "task"):
...         use(index, future.result())

``ADDRESS`` is a running scheduler (``tcp://host:8786``, started with ``dask scheduler`` and
``dask worker``, or by dask-jobqueue); ``local:N`` starts a ``LocalCluster`` of N single-threaded
worker processes for this run. Workers read the inputs and write their results (frame shards,
scans, cached estimates) on storage every worker sees; the client (the ``kittiodom`` process)
writes the commit file (manifest, metrics) last, as with ``--workers``. A task whose worker dies is
run again by Dask on another worker (``distributed.scheduler.allowed-failures``); every file a task
writes goes through :mod:`kittiodom.atomic`, so a killed task leaves at most a ``.*.tmp-*`` name
that the job removes. ``dask`` is imported only here and only when a scheduler is asked for
(``pip install 'kittiodom[cluster]'``).
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from kittiodom.errors import InputError, KittiodomError

INSTALL = "pip install 'kittiodom[cluster]'"
SCHEDULER_HELP = ("run on Dask: ADDRESS of a running scheduler (tcp://host:8786) or local:N for N local "
                  "worker processes; paths must be on storage every worker sees (docs/scale.md)")
_LOCAL = re.compile(r"local:(\d+)")


def parse_scheduler(spec: str) -> int | str:
    """``local:N`` → N (worker processes), anything else → the scheduler address as given."""
    m = _LOCAL.fullmatch(spec.strip())
    if m:
        n = int(m.group(1))
        if n < 1:
            raise InputError(f"--scheduler {spec}: local:N needs at least one worker")
        return n
    if spec.startswith("local"):
        raise InputError(f"--scheduler {spec!r}: expected local:N (N worker processes) or a scheduler address")
    if "://" not in spec and ":" not in spec:
        raise InputError(f"--scheduler {spec!r}: expected a scheduler address such as tcp://host:8786, or local:N")
    return spec


def dataset_path(spec: str) -> Path:
    """The folder a ``--dataset`` spec names (a KITTI_ROOT, or the scans of ``folder:PATH``)."""
    from kittiodom.folder_dataset import PREFIX

    return Path(spec[len(PREFIX):] if str(spec).startswith(PREFIX) else spec)


def check_workers_flag(scheduler: str | None, workers: int, default: int = 1) -> None:
    """``--scheduler`` and ``--workers`` choose the executor: refuse both at once."""
    if scheduler is not None and workers != default:
        raise InputError("--scheduler and --workers exclude each other (the cluster's workers do the work)")


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise KittiodomError(f"--scheduler needs dask.distributed, which is not installed: {INSTALL}") from None
    return distributed


def _sees(paths: dict[str, tuple[str, str]]) -> dict[str, str]:
    """Runs on every worker: which of ``paths`` (``what: (path, "dir" | "file")``) it cannot see."""
    missing = {}
    for what, (path, kind) in paths.items():
        p = Path(path)
        ok = p.is_dir() if kind == "dir" else p.is_file()
        if ok and kind == "dir" and what.endswith("(write)"):
            ok = os.access(p, os.W_OK)
        if not ok:
            missing[what] = path
    return missing


def check_paths(client, paths: dict[str, tuple[Path, str]]) -> None:
    """Raise :class:`InputError` when a connected worker cannot see one of ``paths``.

    ``paths`` maps the flag (``"--dataset"``) to ``(absolute path, "dir" or "file")``; a name
    ending in ``(write)`` must also be writable. All workers run the check now (later ones are not
    checked; a task of theirs fails on the missing file instead).
    """
    wanted = {what: (str(Path(p).resolve()), kind) for what, (p, kind) in paths.items()}
    found = client.run(_sees, wanted)
    for worker, missing in sorted(found.items()):
        for what, path in missing.items():
            flag = what.replace(" (write)", "")
            verb = "cannot write" if what.endswith("(write)") else "cannot see"
            raise InputError(f"{flag}: Dask worker {worker} {verb} this path; it must be on storage every worker "
                             "shares (docs/scale.md)", path)


@contextlib.contextmanager
def connect(spec: str, paths: dict[str, tuple[Path, str]] | None = None) -> Iterator[Any]:
    """A ``distributed.Client`` of ``spec`` (:func:`parse_scheduler`), closed (and a local cluster
    shut down) when the block ends. Raises :class:`KittiodomError` when dask.distributed is
    missing or the scheduler cannot be reached, :class:`InputError` when a worker cannot see
    ``paths`` (:func:`check_paths`); nothing is written before these checks."""
    target = parse_scheduler(spec)
    distributed = _import_distributed()
    import logging

    with contextlib.ExitStack() as stack:
        if isinstance(target, int):
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=target, threads_per_worker=1, processes=True, dashboard_address=":0",  # a free port
                silence_logs=logging.ERROR,
            ))
            client = stack.enter_context(distributed.Client(cluster))
        else:
            try:
                client = distributed.Client(target)
            except (OSError, TimeoutError, ValueError) as exc:
                reason = " ".join(str(exc).split()) or type(exc).__name__
                raise KittiodomError(f"--scheduler {spec}: cannot reach the Dask scheduler ({reason})") from None
            stack.enter_context(client)
            if not client.scheduler_info().get("workers"):
                try:
                    client.wait_for_workers(1, timeout=_connect_timeout())
                except (OSError, TimeoutError) as exc:
                    raise KittiodomError(f"--scheduler {spec}: the scheduler has no workers ({exc})") from None
        if paths:
            check_paths(client, paths)
        yield client


def _connect_timeout() -> float:
    import dask
    from distributed.utils import parse_timedelta

    return parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"))


def as_completed_results(futures: list, desc: str, unit: str, total: int | None = None,
                         show: bool = True) -> Iterable[tuple[int, Any]]:
    """``(index into futures, future)`` as the futures finish, behind a progress bar that follows them.

    Results stay on the workers until ``future.result()`` asks for one (it re-raises the task's
    error); leaving the loop early cancels the futures not yet done.
    """
    distributed = _import_distributed()
    from kittiodom.progress import progress

    index = {f.key: i for i, f in enumerate(futures)}
    done = distributed.as_completed(futures)
    it = progress(done, desc=desc, total=total or len(futures), unit=unit) if show else done
    try:
        for future in it:
            yield index[future.key], future
    finally:
        for f in futures:
            if not f.done():
                f.cancel()


def task_overhead(client, n: int = 200) -> float:
    """Seconds of scheduling per task: ``n`` no-op tasks submitted and gathered, divided by ``n``."""
    import time

    t0 = time.perf_counter()
    futures = client.map(_noop, range(n), pure=False)
    client.gather(futures)
    return (time.perf_counter() - t0) / n


def _noop(x: int) -> int:
    return x


# --- prepare ----------------------------------------------------------------------------------

FRAMES_PER_TASK = 8
"""Frames sampled by one Dask task of ``prepare`` (a shard is assembled from its frames' tasks)."""


def _sample_chunk(tasks: list[tuple[str, list[int]]], config_dict: dict) -> list:
    """Worker: :func:`kittiodom.prepare._process_frame` of each ``(scan path, seed)``."""
    from kittiodom import prepare

    prepare._init_worker(config_dict)
    return [prepare._process_frame(t) for t in tasks]


def _write_shard(job, config_dict: dict, storage, skip_bad: bool, *chunks: list):
    """Worker: write the frame shard of ``job`` (atomically) from its frames' sampled chunks;
    returns its header, or ``("error", message, path)`` for a bad frame without ``skip_bad``."""
    import itertools

    from kittiodom.prepare import write_shard
    from kittiodom.sampling import SamplingConfig

    try:
        return write_shard(job, itertools.chain.from_iterable(chunks), SamplingConfig.from_dict(config_dict),
                           storage, skip_bad)
    except InputError as exc:
        return ("error", str(exc), job.path)


def prepare_on_dask(client, jobs: list, tasks: list[tuple[str, list[int]]], config, storage, request) -> list[dict]:
    """Sample the frames of ``jobs`` (their ``tasks``, in order) on the cluster and write one shard
    per job on the workers; returns the shard headers in job order (see :func:`_write_shard`)."""
    config_dict = config.to_dict()
    futures, writers, parts = [], [], {}
    at = 0
    for job in jobs:
        chunks = []
        for start in range(0, len(job.frames), FRAMES_PER_TASK):
            part = tasks[at + start : at + min(start + FRAMES_PER_TASK, len(job.frames))]
            chunks.append(client.submit(_sample_chunk, part, config_dict, pure=False))
        at += len(job.frames)
        futures += chunks
        writers.append(len(futures))
        parts[len(futures)] = chunks
        futures.append(client.submit(_write_shard, job, config_dict, storage, request.skip_bad, *chunks, pure=False))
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


# --- simulate ---------------------------------------------------------------------------------

SCANS_PER_TASK = 4
"""Scans written by one Dask task of ``simulate``."""
_SCANNERS: dict = {}  # per worker process: the scanner of the run being simulated, by run token


def _simulate_chunk(world, config, seq_dir: str, Q, frames: list[int], token: str) -> int:
    """Worker: write scans and labels of ``frames`` (each file atomically); returns the points written."""
    from kittiodom.sim import writer

    if token not in _SCANNERS:
        from kittiodom.sim.scanner import Scanner

        _SCANNERS.clear()
        _SCANNERS[token] = Scanner(world, config.sensor, config.seed)
    writer._WORKER.update(scanner=_SCANNERS[token], seq_dir=Path(seq_dir), Q=Q, rate=config.sensor.rate_hz)
    return sum(writer._write_frame(k) for k in frames)


def simulate_on_dask(client, todo: list[int], world, config, seq_dir: Path, Q, progress: bool = True) -> None:
    """Write the scans ``todo`` of a simulated sequence on the cluster's workers (the world and the
    poses are sent to each worker once)."""
    import uuid

    world_f, q_f = client.scatter([world, Q], broadcast=True)
    token = uuid.uuid4().hex
    futures = [client.submit(_simulate_chunk, world_f, config, str(seq_dir), q_f, todo[i : i + SCANS_PER_TASK],
                             token, pure=False) for i in range(0, len(todo), SCANS_PER_TASK)]
    for _, future in as_completed_results(futures, f"simulate {seq_dir.name}", "task", show=progress):
        future.result()
