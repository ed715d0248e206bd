"""The one executor of parallel work: ``--workers N`` local processes or a Dask cluster (``--scheduler``).

>>> from kittiodom.executor import Work, results
>>> with results(Work(sample_frame, init_worker, (config,)), tasks, workers=4, desc="prepare",
...              unit="frame") as done:
...     for value in done:          # in task order; leaving the block cancels the queued tasks
...         use(value)

A :class:`Work` is a per-task function and an initializer run once in every worker process (both
module-level functions, so that they travel by name). :func:`results` runs it serially
(``workers=1``), in a process pool, or on a ``distributed.Client`` (:func:`scheduled`), behind a
progress bar. :func:`scheduled` connects to ``--scheduler ADDRESS`` (a running scheduler,
``tcp://host:8786``) or starts ``local:N`` (a ``LocalCluster`` of N single-threaded worker
processes for this run). ``dask`` is imported only when a scheduler is asked for
(``pip install 'kittiodom[cluster]'``). Workers read the inputs and write their results on storage
every worker sees; the caller writes the commit file (manifest, metrics) last. A Dask task whose
worker dies is run again on another worker; every file a task writes goes through
:mod:`kittiodom.atomic`.

Ctrl-C with a process pool: only the main process handles it. A terminal sends SIGINT to every
process of the foreground group; the workers are started inside :func:`workers_ignore_interrupts`
and never see it. A Ctrl-C that reaches the main process while they start is held back until every
worker is registered with the pool, then ends the run: the queued tasks are cancelled and the
running ones ended. A worker also ends when its parent dies, even by SIGKILL
(:func:`_die_with_parent`), instead of finishing the queued tasks for no one.
"""

from __future__ import annotations

import collections
import contextlib
import os
import re
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kittiodom.errors import InputError, KittiodomError
from kittiodom.validate import MAX_WORKERS, check_number

INSTALL = "pip install 'kittiodom[cluster]'"
SCHEDULER_HELP = ("run on Dask: ADDRESS of a running scheduler (tcp://host:8786) or local:N for N local "
                  "worker processes; paths must be on storage every worker sees (docs/scale.md)")
_LOCAL = re.compile(r"local:(\d+)")


@dataclass(frozen=True)
class Work:
    """What a worker does: ``function(task)`` for each task, after ``initializer(*initargs)`` once per process."""

    function: Callable[[Any], Any]
    initializer: Callable[..., None] | None = None
    initargs: tuple = ()


def check_workers(workers: int, scheduler: str | None = None) -> int:
    """``--workers`` as an int in ``1..MAX_WORKERS``; refuses it beside ``--scheduler`` (one line each)."""
    workers = check_number("--workers", workers, 1, MAX_WORKERS, integer=True)
    if scheduler is not None and workers != 1:
        raise InputError("--scheduler and --workers exclude each other (the cluster's workers do the work)")
    return workers


# --- the process pool ---------------------------------------------------------------------------

@contextlib.contextmanager
def workers_ignore_interrupts() -> Iterator[None]:
    """Start worker processes in this block: they never see SIGINT; one that reaches the main
    process meanwhile is raised as ``KeyboardInterrupt`` when the block ends.

    The main thread *blocks* SIGINT here, and a process inherits the signal mask of the thread that
    starts it (through fork and exec, and on to what multiprocessing's forkserver forks), so the
    workers keep it blocked for life. A native thread (BLAS, TBB) that does not block it runs
    Python's handler, replaced inside the block by one that only records the signal.
    """
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be changed in the main thread
        return
    from multiprocessing import resource_tracker

    # started here, not inside the block: starting it unblocks SIGINT in the calling thread
    resource_tracker.ensure_running()
    caught: list[int] = []
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # one still pending reaches `previous` now
    if caught:
        raise KeyboardInterrupt


def _context(start: str, preload: Sequence[str]):
    """The multiprocessing context: ``spawn``, or ``forkserver`` (where available) whose server
    imports ``preload`` once and ignores Ctrl-C like the workers it forks."""
    import multiprocessing as mp

    if start != "forkserver" or "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(preload))
    from multiprocessing import forkserver

    with workers_ignore_interrupts():
        forkserver.ensure_running()
    return ctx


PARENT_POLL_S = 1.0
"""Seconds between a worker's checks that its parent still lives (:func:`_die_with_parent`)."""


def _die_with_parent(main_pid: int) -> None:
    """In a worker process: end it when its parent dies, however the parent died (a SIGKILL gives
    the pool no chance to stop its workers, which would otherwise finish their queued tasks, minutes
    of writing files no run will use). ``main_pid``: the process that started the pool.

    On Linux the kernel sends SIGKILL to the process when its parent exits (``prctl``
    ``PR_SET_PDEATHSIG``); SIGKILL, since a worker ignores or blocks the softer signals. That has
    no equivalent elsewhere (macOS, BSD), and it fires only for a parent that is still there when
    it is set; so a daemon thread also checks every :data:`PARENT_POLL_S` s that ``os.getppid()``
    is still the parent seen at start (a process is given another parent, init or a subreaper, the
    moment its own exits) and that ``main_pid`` still exists. The parent is the main process for
    ``spawn``, multiprocessing's fork server for ``forkserver``, which exits as soon as the main
    process is gone.
    """
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1: PR_SET_PDEATHSIG

    def orphaned() -> bool:
        if os.getppid() != parent:
            return True
        try:
            os.kill(main_pid, 0)
        except ProcessLookupError:
            return True
        except OSError:
            pass  # exists, owned by someone else: not ours to judge
        return False

    if orphaned():  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while not orphaned():
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="kittiodom-parent-watch", daemon=True).start()


def _start_worker(main_pid: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """A pool worker's initializer: :func:`_die_with_parent`, then the work's own."""
    _die_with_parent(main_pid)
    if initializer is not None:
        initializer(*initargs)


POLL_S = 0.5
"""Seconds the main thread waits on a worker at a time: between waits it handles a Ctrl-C that a
native thread (Open3D, TBB, BLAS) received, which would otherwise wait for the task to end."""


def _call_each(function: Callable[[Any], Any], tasks: Sequence) -> list:
    """Worker: ``function`` of each of ``tasks`` (a chunk of them, in order)."""
    return [function(task) for task in tasks]


def _result(future) -> Any:
    """``future.result()``, waiting :data:`POLL_S` at a time."""
    while True:
        try:
            return future.result(timeout=POLL_S)
        except TimeoutError:
            if future.done():
                raise  # the task's own TimeoutError


def _in_order(queue: collections.deque) -> Iterator:
    """The results of the futures in ``queue`` (each a list of task results), in order; a future
    leaves the queue once read, so that results are not all kept."""
    while queue:
        yield from _result(queue.popleft())


def _as_completed(pending: set) -> Iterator:
    """The results of the futures in ``pending`` as they finish, waiting :data:`POLL_S` at a time."""
    from concurrent.futures import FIRST_COMPLETED, wait

    while pending:
        finished, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
        for future in finished:
            yield future.result()


@contextlib.contextmanager
def _pool(work: Work, tasks: Sequence, workers: int, ordered: bool, chunksize: int, start: str,
          preload: Sequence[str]) -> Iterator[Iterator]:
    from concurrent.futures import ProcessPoolExecutor

    # an executor, not multiprocessing.Pool: a worker that dies raises BrokenProcessPool instead
    # of being respawned forever
    ctx = _context(start, preload)
    starting = workers_ignore_interrupts()
    pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_start_worker,
                               initargs=(os.getpid(), work.initializer, work.initargs))
    try:
        with starting:  # the workers start here; a Ctrl-C meanwhile waits until each is registered
            if ordered:
                done = _in_order(collections.deque(pool.submit(_call_each, work.function, tasks[i : i + chunksize])
                                                   for i in range(0, len(tasks), chunksize)))
            else:
                done = _as_completed({pool.submit(work.function, task) for task in tasks})
        yield done
    except KeyboardInterrupt:
        _stop(pool)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # done, an error or a Ctrl-C: no queued task starts


def _stop(pool) -> None:
    """After a Ctrl-C: end the running tasks now (the workers ignore SIGINT, and a task may be a
    whole sequence's estimate); the shutdown that follows cancels the queued ones. Every file a
    task writes is atomic, so an ended task leaves at most a temporary file, which the next run removes."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):  # the stdlib has no public handle
        process.terminate()


def _serial(work: Work, tasks: Sequence) -> Iterator:
    if work.initializer is not None:
        work.initializer(*work.initargs)
    return map(work.function, tasks)


@contextlib.contextmanager
def results(work: Work, tasks: Sequence, workers: int = 1, *, desc: str, unit: str, progress: bool = True,
            ordered: bool = True, chunksize: int = 1, client=None, per_task: int = 1, start: str = "spawn",
            preload: Sequence[str] = ()) -> Iterator[Iterator]:
    """An iterator of ``work.function(task)`` for ``tasks``, in task order (``ordered``) or as they finish.

    ``workers=1`` runs them in this process; more, in a pool of that many processes (``start``:
    ``"spawn"``, or ``"forkserver"`` with modules to ``preload``), ``chunksize`` tasks at a time;
    with a ``distributed.Client``, on its workers, ``per_task`` tasks a Dask task (the initializer's
    arguments are sent to each worker once). The workers live exactly as long as the block: leaving
    it (done, an error, a Ctrl-C) cancels the queued tasks.
    """
    def shown(it: Iterator) -> Iterator:
        from kittiodom.progress import progress as bar

        return iter(bar(it, desc=desc, total=len(tasks), unit=unit)) if progress else it

    if not tasks:
        yield iter(())
    elif client is not None:
        with _on_dask(client, work, tasks, ordered, per_task) as done:
            yield shown(done)
    elif workers <= 1:
        yield shown(_serial(work, tasks))
    else:
        with _pool(work, tasks, min(workers, len(tasks)), ordered, chunksize, start, preload) as done:
            yield shown(done)


# --- Dask -------------------------------------------------------------------------------------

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

    ``paths`` maps the flag (``"--dataset"``) to ``(path, "dir" or "file")``; a name ending in
    ``(write)`` must also be writable. All workers run the check now (later ones are not checked;
    a task of theirs fails on the missing file instead).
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


@contextlib.contextmanager
def scheduled(scheduler: str | None, paths: dict[str, tuple[Path, str]]) -> Iterator[Any]:
    """The ``distributed.Client`` of ``--scheduler`` (:func:`connect`), or ``None`` without one
    (the work then runs in ``--workers`` processes)."""
    if scheduler is None:
        yield None
        return
    with connect(scheduler, paths) as client:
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


_INITIALIZED: dict[str, str] = {}  # per Dask worker process: the token of the work last initialized


def run_chunk(token: str, work: Work, tasks: list, *initargs) -> list:
    """Dask worker: ``work.function`` of each of ``tasks``, after its initializer (once per worker
    process and ``token``; ``initargs`` are the initializer's arguments, resolved by Dask)."""
    if work.initializer is not None and _INITIALIZED.get("token") != token:
        work.initializer(*initargs)
        _INITIALIZED["token"] = token
    return [work.function(task) for task in tasks]


def submit_chunks(client, work: Work, tasks: Sequence, per_task: int, token: str | None = None,
                  initargs: tuple | None = None) -> list:
    """Futures of :func:`run_chunk` over ``tasks``, ``per_task`` tasks each; the initializer's
    arguments are scattered to every worker once unless ``initargs`` (already futures) are given."""
    if initargs is None:
        initargs = tuple(client.scatter(list(work.initargs), broadcast=True)) if work.initargs else ()
    token = token or uuid.uuid4().hex
    bare = Work(work.function, work.initializer)
    return [client.submit(run_chunk, token, bare, list(tasks[i : i + per_task]), *initargs, pure=False)
            for i in range(0, len(tasks), per_task)]


@contextlib.contextmanager
def _on_dask(client, work: Work, tasks: Sequence, ordered: bool, per_task: int) -> Iterator[Iterator]:
    futures = submit_chunks(client, work, tasks, per_task)

    def done() -> Iterator:
        finished = iter(futures) if ordered else (f for _, f in as_completed_results(futures, "", "", show=False))
        for f in finished:
            yield from f.result()
            f.release()  # its results leave the cluster's memory

    try:
        yield done()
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
