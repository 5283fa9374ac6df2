"""Compiled calls that a signal interrupts at once.

A numba kernel holds its thread in native code, and Python runs a signal's handler (SIGTERM's,
Ctrl-C's) only in the main thread between bytecodes: while the main thread is inside a kernel, a
SIGTERM waits for the kernel to return (a 40,000-row all-action rollout: a minute, longer than
Slurm's 30 s between SIGTERM and SIGKILL). So :func:`run` runs a kernel's calls on worker threads
(every kernel here releases the GIL) while the main thread waits for them in steps of
:data:`POLL_S`, between which the handler runs. When the wait raises (the handler's exception,
or any other), the calls' shared ``stop`` flag is set; every long kernel reads it once per step
of its rows and returns at once; :func:`run` waits for them and re-raises. A call that is not
stopped computes exactly what it did inline: the flag is read, never written, by the kernel.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections.abc import Callable, Sequence
from typing import TypeVar

import numpy as np

T = TypeVar("T")

POLL_S = 0.05  # how often the waiting thread returns to the interpreter (its signal handlers)

_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_pid: int | None = None
_pool_lock = threading.Lock()


def _workers() -> concurrent.futures.ThreadPoolExecutor:
    """The process's worker threads (made on first use, again in a forked child)."""
    global _pool, _pool_pid
    with _pool_lock:
        if _pool is None or _pool_pid != os.getpid():
            _pool = concurrent.futures.ThreadPoolExecutor(
                max_workers=max(2, os.cpu_count() or 1), thread_name_prefix="qmax-kernel"
            )
            _pool_pid = os.getpid()
        return _pool


def new_flag() -> np.ndarray:
    """A kernel's ``stop`` argument: one uint8, 0 until the call is to end."""
    return np.zeros(1, np.uint8)


def _result(future: concurrent.futures.Future):
    while True:
        try:
            return future.result(timeout=POLL_S)
        except concurrent.futures.TimeoutError:
            continue


def run(calls: Sequence[Callable[[np.ndarray], T]]) -> list[T]:
    """``[call(stop) for call in calls]``, each on a worker thread, ``stop`` their shared flag
    (:func:`new_flag`); an exception raised while waiting (a signal's) stops every call, which
    is waited for, and is raised again. Not for calls made from inside a call (the workers
    could all be waiting)."""
    stop = new_flag()
    futures = [_workers().submit(call, stop) for call in calls]
    try:
        return [_result(f) for f in futures]
    except BaseException:
        stop[0] = 1
        concurrent.futures.wait(futures)
        raise
