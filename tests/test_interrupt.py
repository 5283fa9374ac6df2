"""A SIGTERM that arrives while compiled code runs: the run ends KILLED (not FAILED), the sweep
stops, and the next launch continues the same MLflow run to the end.

Numba's dispatcher boxes a kernel's result after the kernel returns; a signal handler that raises
there leaves its exception set under a result, and Python reports ``SystemError: ... returned a
result with an exception set`` with the handler's exception as its cause. These tests use a real
compiled kernel and a real signal."""

from __future__ import annotations

import os
import signal
import threading

import numba
import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from conftest import compose_config
from qmax.experiment import runner, signals, tracking
from qmax.method import backends


@numba.njit(nogil=True, cache=False)
def _busy(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A compiled kernel of ~1 s per 10,000 n that returns arrays (the result numba boxes)."""
    a, b = np.zeros(n), np.zeros(n, np.int64)
    x = 0.0
    for i in range(n):
        for j in range(2000):
            x += np.sin(i * j * 1e-9)
        a[i], b[i] = x, i
    return a, b


def _signal_inside_busy() -> None:
    """SIGTERM to this process 0.2 s into a ~4 s compiled kernel."""
    timer = threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        _busy(40_000)
    finally:
        timer.join()


_busy(10)  # compiled at import, not inside the signal's window


def test_a_signal_raised_as_compiled_code_returns_is_found_as_the_interruption():
    previous = signal.signal(signal.SIGTERM, signals._raise_terminated)
    try:
        with pytest.raises(BaseException) as caught:
            _signal_inside_busy()
    finally:
        signal.signal(signal.SIGTERM, previous)
    err = caught.value
    found = signals.interruption(err)
    assert isinstance(found, signals._Terminated), repr(err)
    assert str(found) == "terminated by SIGTERM"
    # plain errors are no interruption, also with a chain, and a cycle in the chain ends the walk
    assert signals.interruption(ValueError("x")) is None
    a, b = ValueError("a"), RuntimeError("b")
    a.__context__, b.__context__ = b, a
    assert signals.interruption(a) is None
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as inner:
            raise RuntimeError("wrapped") from inner
    except RuntimeError as outer:
        assert isinstance(signals.interruption(outer), KeyboardInterrupt)


def test_sigterm_inside_a_kernel_ends_the_run_killed_and_the_next_launch_finishes_it(
    tmp_path, monkeypatch
):
    """A smoke run whose third rollout call runs a compiled kernel that SIGTERM interrupts."""
    overrides = (
        "experiment=smoke", "iterations=4", f"tracking.uri=sqlite:///{tmp_path / 'mlflow.db'}",
        "tracking.experiment=interrupt", f"dataset.cache_dir={tmp_path / 'cache'}",
    )  # fmt: skip
    original, calls = backends.rollout_values, []

    def rollout_then_interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            _signal_inside_busy()
        return original(*args, **kwargs)

    monkeypatch.setattr(backends, "rollout_values", rollout_then_interrupted)
    with pytest.raises(KeyboardInterrupt, match="terminated by SIGTERM"):
        runner.run(compose_config(*overrides))
    assert signal.getsignal(signal.SIGTERM) is not signals._raise_terminated  # the handler is gone

    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}")
    (killed,) = client.search_runs([client.get_experiment_by_name("interrupt").experiment_id])
    assert killed.info.status == tracking.KILLED
    assert killed.data.tags["error"] == "_Terminated: terminated by SIGTERM"
    logged = [m.step for m in client.get_metric_history(killed.info.run_id, "target_mean")]
    assert 1 <= len(logged) < 4, logged

    monkeypatch.setattr(backends, "rollout_values", original)
    assert runner.run(compose_config(*overrides)) == killed.info.run_id  # continued, not new
    done = client.get_run(killed.info.run_id)
    assert done.info.status == tracking.FINISHED
    steps = [m.step for m in client.get_metric_history(done.info.run_id, "target_mean")]
    assert steps == [0, 1, 2, 3]
