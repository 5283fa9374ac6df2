"""Interruptions of a run: SIGTERM (a cluster scheduler's preemption, a ``kill``) handled as
Ctrl-C, so that the run ends KILLED and the next launch continues it."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from qmax.experiment import tracking

log = logging.getLogger("qmax.experiment.runner")


class _Terminated(KeyboardInterrupt):
    """SIGTERM (e.g. from a cluster scheduler), handled like Ctrl-C: the run ends as KILLED."""


def _raise_terminated(signum, frame):
    # a second signal while the run ends (a scheduler may repeat it) is noted, not raised: the
    # end (status KILLED, the error tag, the log, the released lease) is not cut short
    signal.signal(signum, _note_repeated)
    err = _Terminated(f"terminated by {signal.Signals(signum).name}")
    if not tracking.defer(err):  # inside a store call: raised when the call returns
        raise err


def _note_repeated(signum, frame):
    log.warning("%s again: the run is already ending", signal.Signals(signum).name)


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`_Terminated` (in the main thread; elsewhere
    signals cannot be handled and nothing changes); the previous handler comes back after it."""
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        yield
    finally:  # the handler stays until the run has ended (a SIGTERM before that ends it KILLED)
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)


def interruption(err: BaseException) -> BaseException | None:
    """The interruption (Ctrl-C, SIGTERM's :class:`_Terminated`, ``SystemExit``) behind ``err``:
    ``err`` itself, or one in its chain of causes. A signal handler that raises while compiled
    code returns (numba's dispatcher boxing a result) leaves its exception set under a result,
    which Python reports as ``SystemError: ... returned a result with an exception set`` with
    the interruption as its cause; that run was interrupted, not failed."""
    seen: set[int] = set()
    current: BaseException | None = err
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt | SystemExit):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


def exit_now(status: int) -> None:
    """Exit the process at once with ``status``, the logs flushed: for a run that an interruption
    has already ended in the store (KILLED, its lease released). The interpreter's own teardown
    of torch, numba and MLflow takes a second or more, which a scheduler's window between
    SIGTERM and SIGKILL may not have."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(status)
