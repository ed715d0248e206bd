"""Ctrl-C with worker processes: only the main process handles it.

A terminal sends SIGINT to every process of the foreground group; worker processes (and
multiprocessing's forkserver) that receive it while importing or working would each print a
traceback. Started inside :func:`workers_ignore_interrupts`, they never see it: the main thread
*blocks* SIGINT there, and a process inherits the signal mask of the thread that starts it
(through fork and exec, and on to what multiprocessing's forkserver forks), so workers keep it
blocked for life. The main process does not lose a Ctrl-C of that moment: a native thread (BLAS,
TBB) that does not block it runs Python's handler, which is replaced inside the block by one that
only records it; when the block ends (every worker is registered with its pool, so that
shutting the pool down joins it) the recorded Ctrl-C is raised as ``KeyboardInterrupt``.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def workers_ignore_interrupts() -> Iterator[None]:
    """Start worker processes in this block: they never see SIGINT; one that reaches the main
    process meanwhile is raised as ``KeyboardInterrupt`` when the block ends."""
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
