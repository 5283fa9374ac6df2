"""The Slurm launcher on a real one-node Slurm cluster (``scripts/slurm_cluster.sh``): a 2-job
sweep through ``hydra/launcher=submitit_slurm``, one of whose jobs is requeued mid-run with
``scontrol requeue``; it must continue its MLflow run to the history of an uninterrupted run.

The cluster: used when it is up; brought up (and down again afterwards) by the test when the
Slurm packages are installed and the test runs as root; otherwise the test is skipped with the
reason (``scripts/slurm_cluster.sh up``, as root, installs and starts it; ``.ci/run`` does).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from sweeps import CORE, ROOT, Store, finish, start, uri_of, without_time

pytestmark = [pytest.mark.slow, pytest.mark.long]  # a Slurm cluster: `make test-long`

SCRIPT = ROOT / "scripts" / "slurm_cluster.sh"
PARTITION = "debug"
# test_sweep's LONG with 10x the epochs and more iterations: a few seconds of iterations after
# "iter   1/", time to requeue the job mid-run
ITERATIONS = 10
LONG = ["experiment=smoke", f"iterations={ITERATIONS}", "fit.max_epochs=1000", "fit.patience=1000"]
SLURM = [
    "hydra/launcher=submitit_slurm", f"hydra.launcher.partition={PARTITION}",
    "hydra.launcher.timeout_min=10", "hydra.launcher.cpus_per_task=1",
    "hydra.launcher.mem_gb=1", "hydra.launcher.max_num_timeout=3",
]  # fmt: skip


def _script(action: str, timeout: float) -> subprocess.CompletedProcess:
    """``scripts/slurm_cluster.sh ACTION``; a run past ``timeout`` reads as exit status 124."""
    cmd = [str(SCRIPT), action]
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired as err:
        return subprocess.CompletedProcess(cmd, 124, "", f"{action}: no answer in {err.timeout}s")


@pytest.fixture(scope="module")
def cluster():
    """A usable Slurm cluster (partition ``debug``, accounting), or a skip saying why not."""
    if shutil.which("sinfo") and _script("status", 60).returncode == 0:
        yield
        return
    if os.geteuid() != 0:
        pytest.skip("no Slurm cluster is up, and scripts/slurm_cluster.sh up needs root")
    if not (shutil.which("slurmctld") or Path("/usr/sbin/slurmctld").exists()):
        pytest.skip("Slurm is not installed: `scripts/slurm_cluster.sh up` (root) installs it")
    up = _script("up", 300)
    if up.returncode != 0:
        _script("down", 120)  # whatever this `up` started before it failed
        why = (up.stderr or up.stdout).strip().splitlines() or ["no message"]
        pytest.skip(f"scripts/slurm_cluster.sh up failed: {why[-1]}")
    yield
    _script("down", 120)  # stops only what this `up` started


def _wait_for_log(folder: Path, task: str, text: str, proc, timeout: float) -> tuple[str, Path]:
    """(Slurm job id, log path) of array task ``task`` once its submitit log shows ``text``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for log in folder.glob(f".submitit/*_{task}/*_{task}_0_log.out"):
            if text in log.read_text(errors="replace"):
                return log.parent.name, log
        assert proc.poll() is None, "the sweep ended before the job got that far"
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in task {task}'s log after {timeout:.0f}s")


HOLD_S = 3  # > the 1 s resolution of Slurm's credential revocation


def _start_now(job_id: str, timeout: float = 60) -> None:
    """Slurm holds a requeued job back for 2 minutes (its BeginTime); let it start in ``HOLD_S``.

    Not at once: the requeue revokes the stopped instance's job credential, by the second, and a
    launch whose credential dates from that same second is refused on the node ("Killing
    non-startable batch JobId=..: Job credential revoked" in slurmctld's log), which ends the job
    ``FAILED`` (exit code 1) for good. ``starttime=now`` right after the requeue did that in CI."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = subprocess.run(
            ["squeue", "-h", "-j", job_id, "-o", "%T"], capture_output=True, text=True, timeout=30
        ).stdout.strip()
        if state == "PENDING":
            subprocess.run(
                ["scontrol", "update", f"jobid={job_id}", f"starttime=now+{HOLD_S}"], timeout=30
            )
            return
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not return to PENDING after the requeue ({state!r})")


def test_a_requeued_slurm_job_continues_its_mlflow_run(cluster, tmp_path):
    cache = f"dataset.cache_dir={tmp_path / 'cache'}"
    uri = f"tracking.uri={uri_of(tmp_path)}"
    sweep_dir = tmp_path / "slurm"
    reference = start(
        ["-m", *LONG, "seed=0", "hydra/launcher=basic", uri, "tracking.experiment=reference",
         cache, f"hydra.sweep.dir={tmp_path / 'reference'}"]
    )  # fmt: skip
    sweep = start(
        ["-m", *LONG, "seed=0,1", *SLURM, uri, "tracking.experiment=slurm", cache,
         f"hydra.sweep.dir={sweep_dir}"]
    )  # fmt: skip
    try:
        job_id, log = _wait_for_log(sweep_dir, "0", "iter   1/", sweep, timeout=240)
        subprocess.run(["scontrol", "requeue", job_id], check=True, timeout=30)
        _start_now(job_id)
        rc, out = finish(sweep, timeout=300)
    finally:
        if sweep.poll() is None:  # the test failed half-way: nothing of it stays queued
            sweep.kill()
            jobs = {d.name.split("_")[0] for d in sweep_dir.glob(".submitit/*_*") if d.is_dir()}
            subprocess.run(["scancel", *sorted(jobs)], check=False, timeout=30)
    assert rc == 0, out[-3000:]
    assert "Submitit 'slurm' sweep output dir" in out, out[-3000:]
    text = log.read_text(errors="replace")
    assert "terminated by SIGTERM" in text and "ends KILLED" in text, text[-3000:]
    run_ids = set(re.findall(r"MLflow run ([0-9a-f]{32})", text))
    resumed_at = [int(n) for n in re.findall(r"continuing at iteration (\d+)", text)]
    # one run, continued once from where the requeue stopped it, mid-run
    assert len(run_ids) == 1 and len(resumed_at) == 1, text[-3000:]
    assert 1 <= resumed_at[0] < ITERATIONS, text[-3000:]

    rc, ref_out = finish(reference)
    assert rc == 0, ref_out[-3000:]
    after = {r.data.tags["seed"]: r for r in Store(tmp_path, "slurm").runs()}
    assert sorted(after) == ["0", "1"]
    assert all(r.info.status == "FINISHED" for r in after.values())
    assert {after["0"].info.run_id} == run_ids  # the same MLflow run before and after
    ref = Store(tmp_path, "reference")
    (ref_run,) = ref.runs()
    assert after["0"].data.tags["run_key"] == ref_run.data.tags["run_key"]
    history = Store(tmp_path, "slurm").history(after["0"].info.run_id)
    for key in CORE:  # every step once
        assert [s for s, _ in history[key]] == list(range(ITERATIONS)), key
    assert without_time(history) == without_time(ref.history(ref_run.info.run_id))
