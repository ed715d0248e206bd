"""Ctrl-C with worker processes: only the main process handles it.

A terminal sends SIGINT to every process of the foreground group; worker processes (and
multiprocessing's forkserver) that receive it while importing or working would each print a
traceback. Started inside :func:`workers_ignore_interrupts`, they inherit an ignored SIGINT
(Python keeps an ignored SIGINT ignored at start-up, and the forkserver passes it on), so the
main process alone stops, cancels the pool and prints one line.

The main process also *blocks* SIGINT inside the block: a Ctrl-C that arrives while the workers
start stays pending (Linux never discards a blocked signal, ignored or not) and is delivered to
the main process's own handler as soon as the block ends, instead of being lost.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def workers_ignore_interrupts() -> Iterator[None]:
    """Ignore SIGINT while the block starts worker processes, then restore the main process's handler."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be changed in the main thread
        return
    from multiprocessing import resource_tracker

    # started here, not inside the block: starting it unblocks SIGINT (and a Ctrl-C would be lost)
    resource_tracker.ensure_running()
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a Ctrl-C of the meantime is delivered now
