"""Reliability under concurrency and faults (real `src/main.py` processes on a real SQLite
store): one live run per config (a lease), failures that leave a FAILED run with the error and
the log, store errors as one line with exit status 2 and nothing written, and relaunched sweeps
whose skipped runs belong to the new sweep for the analysis."""

import os
import signal
import sqlite3
import time
from pathlib import Path

import pytest

from conftest import compose_config
from qmax import analysis
from qmax.experiment import runner, tracking
from sweeps import LONG, LONG_ITERATIONS, SMOKE, Store, finish, main, start, uri_of


def single(folder: Path, name: str, *overrides: str) -> list[str]:
    """A single run into the store in ``folder`` (experiment `reliability`)."""
    return [
        *overrides, f"tracking.uri={uri_of(folder)}", "tracking.experiment=reliability",
        f"dataset.cache_dir={folder / 'cache'}", f"hydra.run.dir={folder / name}",
    ]  # fmt: skip


def wait_for(proc, text: str, timeout: float = 300) -> str:
    """Read ``proc``'s output until a line holds ``text``; the output so far."""
    seen = []
    t0 = time.time()
    for line in proc.stdout:
        seen.append(line)
        if text in line or time.time() - t0 > timeout:
            break
    return "".join(seen)


@pytest.mark.slow
def test_a_second_launch_leaves_a_live_run_alone(tmp_path):
    """The reported corruption: the same config launched again while its run is RUNNING. The
    second launch exits 2 naming the run and its holder; the first finishes one clean history.
    (The first is paused with SIGSTOP while the second runs, so the overlap is certain.)"""
    first = start(single(tmp_path, "a", *LONG))
    head = wait_for(first, "iter   0/")
    assert "iter   0/" in head, head[-3000:]
    os.kill(first.pid, signal.SIGSTOP)
    try:
        rc, out = main(single(tmp_path, "b", *LONG))
    finally:
        os.kill(first.pid, signal.SIGCONT)
    assert rc == 2, out[-3000:]
    assert "is RUNNING, held by host" in out and f"pid {first.pid}" in out, out[-3000:]
    rc, rest = finish(first)
    assert rc == 0, rest[-3000:]
    store = Store(tmp_path, "reliability")
    (run,) = store.runs()
    assert run.info.status == "FINISHED" and run.info.run_id in out
    steps = [s for s, _ in store.history(run.info.run_id)["target_mean"]]
    assert steps == list(range(LONG_ITERATIONS))  # no step twice, none missing
    assert tracking.LEASE_TAG in run.data.tags


@pytest.mark.slow
def test_resume_wait_waits_for_the_live_run_then_skips_it(tmp_path):
    first = start(single(tmp_path, "a", *LONG))
    wait_for(first, "iter   0/")
    os.kill(first.pid, signal.SIGSTOP)
    try:
        second = start(single(tmp_path, "b", *LONG, "resume=wait"))
        head = wait_for(second, "is RUNNING, held by host")
    finally:
        os.kill(first.pid, signal.SIGCONT)
    rc, out = finish(second)
    out = head + out
    assert rc == 0, out[-3000:]
    assert "wait " in out and "is RUNNING, held by host" in out and "skip " in out, out[-3000:]
    assert finish(first)[0] == 0
    assert len(Store(tmp_path, "reliability").runs()) == 1


def test_lease_freshness():
    now = time.time()
    mine = tracking.lease_value(now)
    assert tracking.lease_is_fresh(mine, now + 1)
    assert not tracking.lease_is_fresh(mine, now + tracking.LEASE_TTL_S + 1)  # not renewed
    dead = mine.replace(f'"pid": {os.getpid()}', '"pid": 999999999')
    assert not tracking.lease_is_fresh(dead, now + 1)  # its process on this host is gone
    other_host = mine.replace('"host": "', '"host": "elsewhere-')
    other = other_host.replace(f'"pid": {os.getpid()}', '"pid": 999999999')
    assert tracking.lease_is_fresh(other, now + 1)  # another host: only the age counts
    assert not tracking.lease_is_fresh(None, now) and not tracking.lease_is_fresh("{bad", now)


@pytest.mark.slow
def test_a_failure_after_the_store_is_reached_leaves_a_failed_run(tmp_path):
    """The dataset cache cannot be written (its folder lies under a plain file): the run exists,
    ends FAILED, carries the error as a tag and the job's log as an artifact."""
    blocker = tmp_path / "plain_file"
    blocker.write_text("not a folder")
    args = single(tmp_path, "a", *SMOKE)
    args = [a for a in args if not a.startswith("dataset.cache_dir=")]
    rc, out = main([*args, f"dataset.cache_dir={blocker / 'cache'}"])
    assert rc != 0 and "ends FAILED" in out, out[-3000:]
    store = Store(tmp_path, "reliability")
    (run,) = store.runs()
    assert run.info.status == "FAILED"
    assert "Not a directory" in run.data.tags["error"] or "NotADirectory" in run.data.tags["error"]
    logs = [a.path for a in store.client.list_artifacts(run.info.run_id, "logs")]
    assert logs == ["logs/main.log"]
    text = Path(store.client.download_artifacts(run.info.run_id, "logs/main.log", str(tmp_path)))
    assert "ends FAILED" in text.read_text()


def _sqlite_ok(path: Path) -> bool:
    with sqlite3.connect(path) as con:
        return con.execute("pragma integrity_check").fetchone()[0] == "ok"


@pytest.mark.parametrize("case", ["not_a_database", "directory", "read_only", "no_server"])
@pytest.mark.slow
def test_a_store_error_is_one_line_exit_2_and_writes_nothing(tmp_path, case):
    if case == "read_only" and os.geteuid() == 0:
        pytest.skip("root writes to read-only folders: the case cannot happen as root")
    folder = tmp_path / "store"
    folder.mkdir()
    if case == "not_a_database":
        db = folder / "mlflow.db"
        db.write_bytes(b"these are not the bytes of a database\n" * 10)
        uri, words = f"sqlite:///{db}", "is not an SQLite database"
    elif case == "directory":
        uri, words = f"sqlite:///{folder}", "is a directory"
    elif case == "read_only":
        folder.chmod(0o555)
        uri, words = f"sqlite:///{folder / 'mlflow.db'}", "read-only"
    else:
        uri, words = "http://127.0.0.1:9", "no MLflow server answers there"
    before = sorted(p.name for p in folder.iterdir())
    contents = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    rc, out = main(
        [*SMOKE, f"tracking.uri={uri}", f"dataset.cache_dir={tmp_path / 'cache'}",
         f"hydra.run.dir={tmp_path / 'run'}"]
    )  # fmt: skip
    assert rc == 2, out[-3000:]
    errors = [line for line in out.splitlines() if "cannot use tracking store" in line]
    assert len(errors) == 1 and words in errors[0] and uri in errors[0], out[-3000:]
    assert "Traceback" not in out
    assert sorted(p.name for p in folder.iterdir()) == before  # no lock file, no database
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == contents
    assert not (tmp_path / "cache").exists()


@pytest.mark.slow
def test_a_relaunched_sweep_analyses_whole(tmp_path):
    """A sweep relaunched into a new folder skips its FINISHED runs; the analysis of the new
    sweep still sees all of them (tag also_sweep_<hash>), and the old sweep keeps them."""
    base = [
        "-m", *SMOKE, "seed=0,1", "hydra/launcher=basic", f"tracking.uri={uri_of(tmp_path)}",
        "tracking.experiment=relaunch", f"dataset.cache_dir={tmp_path / 'cache'}",
    ]  # fmt: skip
    rc, out = main([*base, f"hydra.sweep.dir={tmp_path / 'first'}"])
    assert rc == 0, out[-3000:]
    rc, out = main(
        [*base.copy()[:2], "seed=0,1,2", *base[3:], f"hydra.sweep.dir={tmp_path / 'again'}"]
    )
    assert rc == 0 and out.count("skip ") == 2, out[-3000:]
    uri = uri_of(tmp_path)
    client = analysis.open_store(uri)
    again = analysis.select_runs(client, uri, "relaunch", str(tmp_path / "again"))
    assert sorted(int(r.data.tags["seed"]) for r in again.runs) == [0, 1, 2]
    first = analysis.select_runs(client, uri, "relaunch", str(tmp_path / "first"))
    assert sorted(int(r.data.tags["seed"]) for r in first.runs) == [0, 1]
    # the newest sweep is the default, and it is whole
    assert len(analysis.select_runs(client, uri, "relaunch").runs) == 3


LEARNED = [
    *LONG, "iterations=5", "dynamics=learned", "dynamics.members=3", "dynamics.hidden=[16]",
    "dynamics.max_epochs=20", "dynamics.patience=5",
]  # fmt: skip


@pytest.mark.parametrize("members_use", ["random_step", "random_rollout"])
@pytest.mark.slow
def test_a_learned_run_with_random_members_resumes_exactly(tmp_path, members_use):
    """The learned model's member draws are in the resume state: SIGKILL after iteration 1, the
    relaunch continues the same MLflow run with the history of an uninterrupted run."""
    args = [*LEARNED, f"dynamics.members_use={members_use}"]
    ref = [*args, f"tracking.uri={uri_of(tmp_path)}", "tracking.experiment=reference",
           f"dataset.cache_dir={tmp_path / 'cache'}"]  # fmt: skip
    runner.run(compose_config(*ref))  # the uninterrupted reference, in this process
    killed = single(tmp_path, "k", *args)
    proc = start(killed)
    head = wait_for(proc, "iter   1/")
    assert "iter   1/" in head, head[-3000:]
    proc.kill()
    proc.communicate(timeout=60)
    rc, out = main(single(tmp_path, "k2", *args))
    assert rc == 0 and "resume " in out, out[-3000:]
    (run,) = Store(tmp_path, "reliability").runs()
    (reference,) = Store(tmp_path, "reference").runs()
    got = Store(tmp_path, "reliability").history(run.info.run_id)
    want = Store(tmp_path, "reference").history(reference.info.run_id)
    cache_facts = ("model_fit_s", "model_from_cache")  # the reference fitted the cached model

    def numbers(h: dict) -> dict:
        return {k: v for k, v in h.items() if not k.startswith("time_") and k not in cache_facts}

    assert numbers(got) == numbers(want)
    assert [s for s, _ in got["target_mean"]] == list(range(5))
