"""Losing a node mid-sweep on the multi-node test bed (``scripts/netns_cluster.sh``; fixture
``bed`` in ``conftest.py``). A sweep through ``submitit_slurm`` (jobs on ``qmxc-n1`` and
``qmxc-n2``) and one through Ray (tasks on ``qmxc-head`` and ``qmxc-n1``) run into the test bed's
MLflow server (basic auth); while runs are in progress on ``qmxc-n1``, the node goes away:
``netns_cluster.sh lose qmxc-n1`` SIGKILLs everything there (slurmd, the jobs' processes, the
Ray worker), as a power failure would. Then:

* Slurm sees the node not respond (``SlurmdTimeout``), sets it DOWN and requeues its jobs
  (``JobRequeue=1``; it holds them back for 2 minutes, their BeginTime); they start on
  ``qmxc-n2``; Ray sees the node die and retries its tasks on the head (a task's
  ``max_retries``, here ``hydra.launcher.ray.remote.max_retries``);
* each continued job finds its run RUNNING under the lost node's lease and, with
  ``resume=wait``, waits for the lease to go stale (:data:`qmax.experiment.tracking.LEASE_TTL_S` after the
  last heartbeat), then continues the same MLflow run from its last checkpoint.

Checked for both sweeps: every run FINISHED, one run per config (deleted runs counted too), every
metric's history equal to the basic launcher's (every step once), the runs that were on
``qmxc-n1`` continued in the same MLflow run from an iteration > 0 on another node. Afterwards
``netns_cluster.sh up`` brings ``qmxc-n1`` back (slurmd, Ray worker), so that the test bed serves
the next test as before.
"""

from __future__ import annotations

import re
import subprocess
import threading
import time
import uuid

import pytest
from mlflow.entities import ViewType
from mlflow.tracking import MlflowClient

from sweeps import CORE, Store, start, sweep_args, without_time
from testbed import job_logs, login, on_head, script

pytestmark = [pytest.mark.slow, pytest.mark.long]

LOST = "qmxc-n1"
# ~1 s of fit per iteration and a few requests to the server: each run lasts ~60-100 s here
ITERATIONS = 40
LONG = [
    "experiment=smoke", f"iterations={ITERATIONS}", "fit.max_epochs=5000", "fit.patience=5000",
    "resume=wait",
]  # fmt: skip
# Slurm: 2 jobs per node (cpus_per_task=1 on 2-CPU nodes); Ray: 1 task on the head, 2 on qmxc-n1
SEEDS = {"slurm": "seed=0,1,2,3", "ray": "seed=0,1,2"}
ON_LOST = 2  # runs of each sweep on qmxc-n1 when it goes away
MID_RUN = 2  # ... each with at least this many iterations logged, and not all
RESUMED = re.compile(r"run ([0-9a-f]{32}) \(RUNNING\), continuing at iteration (\d+)")


class Drained:
    """A process's merged output, read as it comes (a pipe left unread would stall a process whose
    output outgrows it: Ray's driver prints its workers' logs)."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.lines, self.ended = proc, [], None
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        self.lines.extend(self.proc.stdout)
        self.ended = time.monotonic()  # its output closed: the process has ended

    def finish(self, timeout: float) -> tuple[int, str]:
        self.proc.wait(timeout=timeout)
        self.thread.join(timeout=30)
        return self.proc.returncode, "".join(self.lines)


def _experiment_runs(client: MlflowClient, name: str) -> list:
    exp = client.get_experiment_by_name(name)
    if exp is None:
        return []
    return client.search_runs([exp.experiment_id], run_view_type=ViewType.ALL)


def _mid_run_on_lost(client: MlflowClient, experiment: str) -> dict[str, str]:
    """{run id: run name} of the experiment's runs in progress on the node to lose."""
    out = {}
    for run in _experiment_runs(client, experiment):
        if run.info.status != "RUNNING" or run.data.tags.get("host") != LOST:
            continue
        steps = len(client.get_metric_history(run.info.run_id, "target_mean"))
        if MID_RUN <= steps < ITERATIONS:
            out[run.info.run_id] = run.info.run_name
    return out


def _wait_mid_run(client, experiments: dict[str, str], procs: dict, timeout: float) -> dict:
    """{launch: {run id: name}} once every launch has :data:`ON_LOST` runs mid-run on the node."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = {k: _mid_run_on_lost(client, e) for k, e in experiments.items()}
        if all(len(v) >= ON_LOST for v in found.values()):
            return found
        for k, p in procs.items():
            assert p.proc.poll() is None, f"{k}: the sweep ended before the node was lost"
        time.sleep(1)
    raise AssertionError(f"not {ON_LOST} runs mid-run on {LOST} after {timeout:.0f}s: {found}")


def test_a_node_lost_mid_sweep_its_slurm_jobs_and_ray_tasks_continue_elsewhere(
    bed, tmp_path, monkeypatch
):
    uri = bed["MLFLOW_TRACKING_URI"]
    tag = uuid.uuid4().hex[:8]  # the server outlives the test: experiments of this test only
    experiments = {k: f"nl-{k}-{tag}" for k in ("slurm", "ray")}
    common = [*LONG, f"tracking.uri={uri}", f"dataset.cache_dir={tmp_path / 'cache'}"]
    t0 = time.monotonic()
    slurm = [
        "-m", *common, SEEDS["slurm"], f"tracking.experiment={experiments['slurm']}",
        f"hydra.sweep.dir={tmp_path / 'slurm'}", "hydra/launcher=submitit_slurm",
        f"hydra.launcher.partition={bed['QMAX_NETNS_PARTITION']}",
        "hydra.launcher.timeout_min=20", "hydra.launcher.cpus_per_task=1",
        "hydra.launcher.mem_gb=1", "hydra.launcher.max_num_timeout=3",
    ]  # fmt: skip
    ray = [
        "-m", *common, SEEDS["ray"], f"tracking.experiment={experiments['ray']}",
        f"hydra.sweep.dir={tmp_path / 'ray'}", "hydra/launcher=ray",
        f"hydra.launcher.ray.init.address={bed['RAY_ADDRESS']}",
        "+hydra.launcher.ray.init.object_store_memory=null",
        "+hydra.launcher.ray.remote.max_retries=3",
    ]  # fmt: skip
    login(bed, monkeypatch)
    client = MlflowClient(tracking_uri=uri)
    procs: dict[str, Drained] = {}
    basic = None
    try:
        procs = {"slurm": Drained(on_head(bed, slurm)), "ray": Drained(on_head(bed, ray))}
        basic = Drained(
            start(sweep_args(tmp_path, "basic", *LONG, SEEDS["slurm"], "hydra/launcher=basic"))
        )
        on_lost = _wait_mid_run(client, experiments, procs, timeout=400)
        t_lost = time.monotonic()
        lost = script("lose", LOST)
        assert lost.returncode == 0, lost.stderr
        outputs = {k: p.finish(900) for k, p in procs.items()}
        ends = {k: p.ended - t_lost for k, p in procs.items()}
        outputs["basic"] = basic.finish(600)
    finally:
        for p in [*procs.values(), *([basic] if basic else [])]:
            if p.proc.poll() is None:
                p.proc.kill()
        jobs = {d.name.split("_")[0] for d in (tmp_path / "slurm").glob(".submitit/*_*")}
        if jobs:  # nothing of a failed test stays queued
            script("exec", "qmxc-head", "scancel", *sorted(jobs))
        back = script("up", timeout=600)  # the lost node back: slurmd (resumed) and Ray worker
    assert back.returncode == 0, (back.stdout + back.stderr)[-2000:]
    for launch, (rc, out) in outputs.items():
        assert rc == 0, f"{launch}: {out[-3000:]}{job_logs(tmp_path / launch)}"

    ref = Store(tmp_path, "basic")
    ref_runs = ref.by_name()
    moved_to = {"slurm": {"qmxc-n2"}, "ray": {"qmxc-head"}}
    report = {}
    for launch, experiment in experiments.items():
        runs = _experiment_runs(client, experiment)
        names = [r.info.run_name for r in runs]
        n_seeds = len(SEEDS[launch].split(","))
        assert len(runs) == len(set(names)) == n_seeds, (launch, names)  # one run per config
        sweep_dir = tmp_path / launch  # whole logs: the Slurm jobs' and Hydra's job logs
        logs = outputs[launch][1] + "".join(
            f.read_text(errors="replace")
            for f in [*sweep_dir.glob(".submitit/*/*_log.*"), *sweep_dir.glob("*/*.log")]
        )
        resumed = {rid: int(i) for rid, i in RESUMED.findall(logs)}
        steps = 0
        for run in runs:
            name, rid = run.info.run_name, run.info.run_id
            assert run.info.status == "FINISHED", (launch, name)
            want = ref_runs[name]
            assert run.data.tags["run_key"] == want.data.tags["run_key"], (launch, name)
            hist = {
                k: sorted((m.step, m.value) for m in client.get_metric_history(rid, k))
                for k in run.data.metrics
            }
            for key in CORE:  # every step once
                assert [s for s, _ in hist[key]] == list(range(ITERATIONS)), (launch, name, key)
            assert without_time(hist) == without_time(ref.history(want.info.run_id)), (launch, name)
            steps += sum(len(v) for v in hist.values())
            if rid in on_lost[launch]:  # the same run, continued elsewhere from its checkpoint
                assert run.data.tags["host"] in moved_to[launch], (launch, name, run.data.tags)
                assert resumed.get(rid, 0) >= 1, (launch, name, resumed, logs[-3000:])
        assert set(on_lost[launch]) <= set(resumed), (launch, on_lost[launch], resumed)
        report[launch] = {
            "runs": len(runs), "metric points checked": steps,
            "lost mid-run": {on_lost[launch][r]: resumed[r] for r in on_lost[launch]},
        }  # fmt: skip
        report[launch]["s from the loss to the sweep's end"] = round(ends[launch])
    print(f"\nnode lost {t_lost - t0:.0f} s after the sweeps started; {report}")
