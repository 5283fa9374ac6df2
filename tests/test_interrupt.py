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
import time

import numba
import numpy as np
import pytest
import torch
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


# --- long compiled calls stop within a step of a signal (qmax.compiled.interrupt) ------------

# mountain car under a random Q-network: every row runs to the end (minutes uninterrupted)
MC_ROWS, MC_STEPS = 20_000, 20_000


def _mountaincar_net():
    from qmax.method.networks import QNetwork

    return QNetwork((64,), "relu", torch.Generator().manual_seed(0), state_dim=2, n_actions=3)


def _starts(n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    pos = -0.6 + 0.2 * torch.rand(n, generator=g, dtype=torch.float64)
    return torch.stack([pos, torch.zeros(n, dtype=torch.float64)], dim=1)


def _seconds_to_interrupt(call, after_s: float = 0.3) -> float:
    """SIGTERM to this process ``after_s`` into ``call()``; the seconds from the signal to the
    interruption that ``call`` raises (it must still be running at the signal)."""
    sent = []
    timer = threading.Timer(
        after_s, lambda: (sent.append(time.monotonic()), os.kill(os.getpid(), signal.SIGTERM))
    )
    previous = signal.signal(signal.SIGTERM, signals._raise_terminated)
    timer.start()
    try:
        call()
    except signals._Terminated:
        return time.monotonic() - sent[0]
    finally:
        timer.join()
        signal.signal(signal.SIGTERM, previous)
    raise AssertionError("the call ended before the signal: make it longer")


@pytest.fixture(scope="module")
def mountaincar_learned():
    """A small learned ensemble of mountain car (its known reward and termination)."""
    import tempfile

    from qmax import data
    from qmax.envs import mountaincar
    from qmax.models import learned

    d = data.load_or_collect(mountaincar.ENV, tempfile.mkdtemp(), 2000, 0)
    fit = learned.EnsembleSettings(
        members=3, hidden=(64, 64), activation="silu", lr=3e-3, batch_size=128, max_epochs=4,
        patience=10, val_fraction=0.2, reward="known", termination="known", seed=0,
    )  # fmt: skip
    use = learned.UseSettings(members_use="mean", pessimism="none", penalty=0.0, error_horizon=10)
    ens = learned.fit_ensemble(d, fit)[0]
    return learned.LearnedModel(
        ens, use, mountaincar.ENV, reward="known", generator=torch.Generator()
    )


@pytest.mark.parametrize("dynamics", ["equations", "learned"])
@pytest.mark.parametrize("what", ["rollouts", "episodes"])
def test_a_sigterm_stops_a_long_kernel_call_within_a_fraction_of_a_second(
    what, dynamics, mountaincar_learned
):
    """Rollouts and episodes of 20,000 steps from 20,000 states (minutes uninterrupted) raise
    the SIGTERM's interruption within 0.5 s of it, and the next call computes what it computed
    before (the flag belongs to one call)."""
    from qmax.envs import mountaincar
    from qmax.models.equations import EquationsModel

    model = EquationsModel(mountaincar.ENV) if dynamics == "equations" else mountaincar_learned
    net, starts = _mountaincar_net(), _starts(MC_ROWS)

    def call(s: torch.Tensor, steps: int):
        if what == "rollouts":
            return backends.rollout_values(model, net, s, steps, 0.99, "numba")
        return backends.episodes(model, net, s, steps, "numba")

    before = call(starts[:600], 50)
    took = _seconds_to_interrupt(lambda: call(starts, MC_STEPS))
    assert took < 0.5, f"{what} on {dynamics}: {took:.2f} s from the signal to the interruption"
    after = call(starts[:600], 50)
    for x, y in zip(
        before if isinstance(before, tuple) else (before,),
        after if isinstance(after, tuple) else (after,),
        strict=True,
    ):
        assert torch.equal(x, y)


# A learned run whose iterations are mostly rollouts (5,000-step horizon on 4,000 rows), so that
# a signal 0.3 s after an iteration's line lands in the next iteration's rollout kernels
LEARNED_LONG = [
    "experiment=smoke", "dynamics=learned", "dataset.size=4000", "rollout.horizon=5000",
    "iterations=4",
]  # fmt: skip


@pytest.mark.slow
def test_sigterm_to_a_learned_run_exits_in_2_s_with_one_line_and_its_command_resumes_it(tmp_path):
    import shlex
    import subprocess
    import sys

    from sweeps import ROOT, Store, env, finish, start, uri_of, without_time

    common = [f"tracking.uri={uri_of(tmp_path)}", f"dataset.cache_dir={tmp_path / 'cache'}"]
    rc, _ = finish(start([*LEARNED_LONG, *common, "tracking.experiment=reference",
                          f"hydra.run.dir={tmp_path / 'ref'}"]))  # fmt: skip
    assert rc == 0
    proc = start([*LEARNED_LONG, *common, "tracking.experiment=killed",
                  f"hydra.run.dir={tmp_path / 'run'}"])  # fmt: skip
    seen, sent = [], None
    for line in proc.stdout:
        seen.append(line)
        if "iter   1/" in line and sent is None:
            time.sleep(0.3)
            sent = time.monotonic()
            proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    took, out = time.monotonic() - sent, "".join(seen)
    assert proc.returncode == 130, out[-3000:]
    assert took < 2.0, f"{took:.2f} s from SIGTERM to the exit"
    assert "Traceback" not in out, out[-3000:]
    last = out.strip().splitlines()[-1]
    assert "ends KILLED: _Terminated: terminated by SIGTERM; resume it with: python " in last, last

    store, ref = Store(tmp_path, "killed"), Store(tmp_path, "reference")
    (killed,) = store.runs()
    assert killed.info.status == tracking.KILLED
    command = shlex.split(last.split("resume it with: ", 1)[1])
    assert command[:2] == ["python", "src/main.py"], command
    resumed = subprocess.run(
        [sys.executable, *command[1:]], cwd=ROOT, env=env(), capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    (done,) = store.runs()
    assert done.info.run_id == killed.info.run_id and done.info.status == tracking.FINISHED
    (reference,) = ref.runs()
    history, expected = (
        without_time(s.history(r.info.run_id)) for s, r in ((store, done), (ref, reference))
    )
    # the reference fitted the learned model, this run found it in the cache
    assert history.pop("model_from_cache") == [(0, 1.0)]
    assert expected.pop("model_from_cache") == [(0, 0.0)]
    assert history == expected
