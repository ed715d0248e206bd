"""The estimates of ``kittiodom evaluate`` as parallel tasks: ``--workers N`` processes or a Dask cluster.

One task is one (estimator, sequence) pair over the ``--frames`` range: an odometry estimator is a
chain over consecutive frames, so a sequence is not cut further. A task runs the estimator in a
worker and writes its estimate into the job's cache (``.OUT_DIR.partial-KEY`` beside ``OUT_DIR``,
atomically, :class:`kittiodom.app.evaluation.EstimateCache`); the client then scores every estimate
from the cache and writes the metrics last, exactly as a serial run does. Trajectory files
(``file:``) are only read, by the client.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from kittiodom.errors import InputError


def _estimate_task(request, label: str, index: int, seq_id: str, out: str, key: str) -> str:
    """Worker: the estimate of estimator ``index`` (``label``) on ``seq_id``, written to the cache."""
    from kittiodom.app.evaluation import EstimateCache, Method, Plan, estimate
    from kittiodom.estimators import registry
    from kittiodom.folder_dataset import open_dataset
    from kittiodom.parsing import parse_frame_range

    spec, params = request.estimators[index]
    method = Method(label, spec, dict(params), registry.create(spec, params))
    seq = open_dataset(request.dataset).sequence(seq_id)
    frames = None
    if request.frames is not None:
        frames = parse_frame_range(request.frames, "--frames", open_ended=True, min_frames=2)
    quiet = dataclasses.replace(request, progress=False)
    cache = EstimateCache(Path(out), key)
    estimate(method, seq, Plan(quiet, Path(out), [seq], [method], frames), cache)
    return f"{label} {seq_id}"


def estimate_in_parallel(plan_, cache) -> None:
    """Run every estimate of ``plan_`` that is neither a trajectory file nor cached yet in
    ``plan_.request.workers`` processes or on ``plan_.request.scheduler``'s Dask workers."""
    request = plan_.request
    todo = [(i, m.label, seq.id) for i, m in enumerate(plan_.methods) if not m.reads_files
            for seq in plan_.sequences if cache.get(m.label, seq.id) is None]
    for _, label, seq_id in todo:
        seq = next(s for s in plan_.sequences if s.id == seq_id)
        if not seq.has_scans:  # the serial run's error, before any task starts
            raise InputError(f"sequence {seq.id} has no scans for estimator {label!r}", seq.velodyne_dir)
    if not todo:
        return
    args = [(request, label, i, seq_id, str(plan_.out), plan_.state_key()) for i, label, seq_id in todo]
    if request.scheduler is not None:
        _on_dask(args, request)
    else:
        _on_pool(args, request)


def _on_pool(args: list[tuple], request) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from kittiodom.progress import progress

    workers = min(request.workers, len(args))
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_estimate_task, *a) for a in args]
        try:
            done = as_completed(futures)
            for future in progress(done, "evaluate", len(futures), "run") if request.progress else done:
                future.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _on_dask(args: list[tuple], request) -> None:
    from kittiodom.cluster import as_completed_results, check_workers_flag, connect, dataset_path

    check_workers_flag(request.scheduler, request.workers)
    out = Path(args[0][4])
    shared = {"--dataset": (dataset_path(request.dataset), "dir"), "--out (write)": (out.parent, "dir")}
    with connect(request.scheduler, shared) as client:
        futures = [client.submit(_estimate_task, *a, pure=False) for a in args]
        for _, future in as_completed_results(futures, "evaluate", "run", show=request.progress):
            future.result()
