"""One live run per config on a real MLflow server (``mlflow server`` on 127.0.0.1, started by
the test): launches of one config that reach the server at the same instant (real processes
released together from a barrier, ``tests/run_job.py``, and held after their first look at
the store until all have looked: the worst case) end with one run holding the history,
equal to an uncontested run's, and every other launch exiting 2 with a message naming that run.
A server has no file lock: the claim is written first and decided by a tie-break
(``qmax.experiment.tracking.claim``); the runs of the launches that lost are withdrawn (tagged, deleted).

Scenarios: 2 and 8 launches of a new config; 8 relaunches of a run that SIGTERM ended KILLED
mid-run (exactly one continues it, from where it stopped).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.entities import ViewType
from mlflow.tracking import MlflowClient

from qmax.experiment import tracking
from servers import MlflowServer
from sweeps import CORE, LONG, LONG_ITERATIONS, SMOKE, SMOKE_ITERATIONS, env, without_time

pytestmark = [pytest.mark.slow, pytest.mark.long]

ROOT = Path(__file__).resolve().parents[1]
JOB = ROOT / "tests" / "run_job.py"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = MlflowServer(tmp_path_factory.mktemp("server"))
    try:
        srv.wait_up()
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


class Launches:
    """``n`` launches of one config (``tests/run_job.py``), each ready and waiting at a barrier,
    then released together."""

    def __init__(
        self, folder: Path, n: int, uri: str, experiment: str, cache: Path, *overrides,
        meet: bool = False,
    ):  # fmt: skip
        folder.mkdir(parents=True, exist_ok=True)
        self.barrier = folder / "go"
        self.procs = []
        args = [*overrides, f"tracking.uri={uri}", f"tracking.experiment={experiment}",
                f"dataset.cache_dir={cache}"]  # fmt: skip
        for i in range(n):
            cmd = [sys.executable, str(JOB), *(["--meet", str(n)] if meet else [])]
            cmd += [str(self.barrier), f"launch{i}", str(i), str(folder)]
            self.procs.append(
                subprocess.Popen(
                    [*cmd, *args],
                    cwd=ROOT,
                    env=env(),
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                )  # fmt: skip
            )

    def release(self, timeout: float = 300) -> None:
        """Once every launch waits at the barrier (imports done, config composed): all go."""
        deadline = time.monotonic() + timeout
        ready = [Path(f"{self.barrier}.ready.{i}") for i in range(len(self.procs))]
        while not all(r.exists() for r in ready):
            assert time.monotonic() < deadline, "the launches did not get ready"
            assert all(p.poll() is None for p in self.procs), self.finish()
            time.sleep(0.05)
        self.barrier.touch()

    def finish(self, timeout: float = 600) -> list[tuple[int, str]]:
        deadline = time.monotonic() + timeout
        out = []
        for p in self.procs:
            text, _ = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            out.append((p.returncode, text))
        return out

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def history(client: MlflowClient, run_id: str) -> dict[str, list[tuple[int, float]]]:
    run = client.get_run(run_id)
    return {
        key: sorted((m.step, m.value) for m in client.get_metric_history(run_id, key))
        for key in run.data.metrics
    }


def runs_of(client: MlflowClient, experiment: str, view=ViewType.ACTIVE_ONLY) -> list:
    exp = client.get_experiment_by_name(experiment)
    return [] if exp is None else client.search_runs([exp.experiment_id], run_view_type=view)


@pytest.fixture(scope="module")
def reference(server, cache, tmp_path_factory):
    """Uncontested runs of the smoke and the longer config: their histories."""
    folder = tmp_path_factory.mktemp("reference")
    out = {}
    for name, overrides in (("smoke", SMOKE), ("long", LONG)):
        one = Launches(folder / name, 1, server.uri, f"reference-{name}", cache, *overrides)
        one.release()
        ((rc, text),) = one.finish()
        assert rc == 0, text[-3000:]
        client = MlflowClient(tracking_uri=server.uri)
        (run,) = runs_of(client, f"reference-{name}")
        out[name] = without_time(history(client, run.info.run_id))
    return out


def check_one_run(client, experiment, results, iterations, ref) -> tuple[str, dict[str, int]]:
    """One active run, FINISHED, every step once, the reference's numbers; every other launch
    exited 2 naming it; the withdrawn runs tagged and empty. (winner, count of each outcome)"""
    runs = runs_of(client, experiment)
    assert len(runs) == 1, [(r.info.run_id, r.info.status) for r in runs]
    (run,) = runs
    rid = run.info.run_id
    assert run.info.status == "FINISHED"
    hist = history(client, rid)
    for key in CORE:  # every step once: nothing lost, nothing doubled
        assert [s for s, _ in hist[key]] == list(range(iterations)), key
    assert without_time(hist) == ref
    outcomes: dict[str, int] = {"ran": 0, "lost the tie-break": 0, "found it live": 0}
    for rc, text in results:
        if rc == 0:
            outcomes["ran"] += 1
            assert f"run {rid}" in text, text[-3000:]
            continue
        assert rc == 2 and "Traceback" not in text, text[-3000:]
        (line,) = [t for t in text.splitlines() if t.startswith("live: ")]
        assert f"run {rid} of this config" in line and "not touched" in line, line
        if "at the same time" in line:
            outcomes["lost the tie-break"] += 1
        else:
            assert "is RUNNING, held by host" in line, line
            outcomes["found it live"] += 1
    assert outcomes["ran"] == 1, outcomes
    for gone in runs_of(client, experiment, ViewType.DELETED_ONLY):
        assert gone.data.tags[tracking.LOST_TAG] == rid
        assert gone.info.status == "KILLED" and not gone.data.metrics
    return rid, outcomes


@pytest.mark.parametrize("n", [2, 8])
def test_simultaneous_launches_of_a_new_config_make_one_run(server, cache, reference, tmp_path, n):
    client = MlflowClient(tracking_uri=server.uri)
    experiment = f"race-{n}"
    launches = Launches(tmp_path, n, server.uri, experiment, cache, *SMOKE, meet=True)
    try:
        launches.release()
        t0 = time.monotonic()
        results = launches.finish()
        wall = time.monotonic() - t0
    finally:
        launches.kill()
    rid, outcomes = check_one_run(client, experiment, results, SMOKE_ITERATIONS, reference["smoke"])
    withdrawn = runs_of(client, experiment, ViewType.DELETED_ONLY)
    assert len(withdrawn) == outcomes["lost the tie-break"]
    # every launch found no run (they met after the first look): all but one lost the tie-break
    assert outcomes == {"ran": 1, "lost the tie-break": n - 1, "found it live": 0}, outcomes
    starts = [r.info.start_time for r in [*withdrawn, *runs_of(client, experiment)]]
    print(
        f"{n} launches: {outcomes}, run {rid}, runs created within "
        f"{max(starts) - min(starts)} ms, {wall:.1f} s after the release"
    )


def test_simultaneous_relaunches_of_a_killed_run_continue_it_once(
    server, cache, reference, tmp_path
):
    client = MlflowClient(tracking_uri=server.uri)
    experiment = "race-resume"
    first = Launches(tmp_path / "first", 1, server.uri, experiment, cache, *LONG)
    first.release()
    proc, seen = first.procs[0], []
    for line in proc.stdout:
        seen.append(line)
        if "iter   1/" in line:
            os.kill(proc.pid, signal.SIGTERM)
            break
    rest, _ = proc.communicate(timeout=120)
    text = "".join(seen) + rest
    assert proc.returncode != 0 and "ends KILLED" in text, text[-3000:]
    (killed,) = runs_of(client, experiment)
    assert killed.info.status == "KILLED"
    assert not tracking.lease_is_fresh(killed.data.tags[tracking.LEASE_TAG], time.time())
    logged = len(client.get_metric_history(killed.info.run_id, "target_mean"))
    assert 1 <= logged < LONG_ITERATIONS

    n = 8
    launches = Launches(tmp_path / "again", n, server.uri, experiment, cache, *LONG, meet=True)
    try:
        launches.release()
        t0 = time.monotonic()
        results = launches.finish()
        wall = time.monotonic() - t0
    finally:
        launches.kill()
    rid, outcomes = check_one_run(client, experiment, results, LONG_ITERATIONS, reference["long"])
    assert rid == killed.info.run_id  # the same MLflow run, continued once
    (winner,) = [t for rc, t in results if rc == 0]
    # it continues after the last iteration whose resume state was saved: the SIGTERM may land
    # between an iteration's metrics and its checkpoint (then that iteration runs again; the
    # history above is still every step once)
    (at,) = re.findall(r"continuing at iteration (\d+)", winner)
    assert logged - 1 <= int(at) <= logged, (at, logged, winner[-3000:])
    assert not runs_of(client, experiment, ViewType.DELETED_ONLY)
    assert outcomes == {"ran": 1, "lost the tie-break": n - 1, "found it live": 0}, outcomes
    print(f"{n} relaunches: {outcomes}, run {rid} continued at {logged}, {wall:.1f} s")
