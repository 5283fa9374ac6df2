"""Sweeps across nodes on the multi-node test bed (``scripts/netns_cluster.sh``: three nodes as
network namespaces on a private bridge; an MLflow server, slurmctld and a Ray head on
``qmxc-head``, slurmd on ``qmxc-n1`` and ``qmxc-n2``, a Ray worker on ``qmxc-n1``). From the head
node, the smoke sweep seed=0-3 through ``submitit_slurm`` and through Ray into the one server:
every run FINISHED, tagged with the node it ran on (both Slurm nodes, both Ray nodes used), with
the basic launcher's histories (run here into a SQLite store). The server runs MLflow's basic
auth: the jobs log in with the test bed's client login, from the environment.

The test bed (the ``bed`` fixture of ``conftest.py``) is used when it is up; brought up (and down
again when the session ends) when this runs as root with network namespaces and the Slurm
packages; otherwise the test skips with the reason.
"""

from __future__ import annotations

import uuid

import pytest
from mlflow.tracking import MlflowClient

from sweeps import SMOKE, Store, finish, start, sweep_args, without_time
from testbed import job_logs, login, on_head

pytestmark = [pytest.mark.slow, pytest.mark.long]

SEEDS = "seed=0,1,2,3"
NAMES = [f"experiment=smoke,seed={s}" for s in range(4)]


def test_sweeps_across_nodes_through_slurm_and_ray_give_the_basic_launchers_numbers(
    bed, tmp_path, monkeypatch
):
    uri = bed["MLFLOW_TRACKING_URI"]
    tag = uuid.uuid4().hex[:8]  # the server outlives the test: experiments of this test only
    common = [*SMOKE, SEEDS, f"tracking.uri={uri}", f"dataset.cache_dir={tmp_path / 'cache'}"]
    slurm = on_head(bed, [
        "-m", *common, f"tracking.experiment=mn-slurm-{tag}", f"hydra.sweep.dir={tmp_path / 'slurm'}",
        "hydra/launcher=submitit_slurm", f"hydra.launcher.partition={bed['QMAX_NETNS_PARTITION']}",
        "hydra.launcher.timeout_min=10", "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=1",
    ])  # fmt: skip
    ray = on_head(bed, [
        "-m", *common, f"tracking.experiment=mn-ray-{tag}", f"hydra.sweep.dir={tmp_path / 'ray'}",
        "hydra/launcher=ray", f"hydra.launcher.ray.init.address={bed['RAY_ADDRESS']}",
        "+hydra.launcher.ray.init.object_store_memory=null",
    ])  # fmt: skip
    basic = start(sweep_args(tmp_path, "basic", *SMOKE, SEEDS, "hydra/launcher=basic"))
    outputs = {"slurm": finish(slurm, 900), "ray": finish(ray, 900), "basic": finish(basic, 900)}
    for launch, (rc, out) in outputs.items():
        assert rc == 0, f"{launch}: {out[-3000:]}{job_logs(tmp_path / launch)}"
    ref = Store(tmp_path, "basic").by_name()
    assert sorted(ref) == NAMES
    login(bed, monkeypatch)  # the server's basic auth: the clients' user (`netns_cluster.sh env`)
    client = MlflowClient(tracking_uri=uri)
    nodes = {}
    for launch in ("slurm", "ray"):
        exp = client.get_experiment_by_name(f"mn-{launch}-{tag}")
        runs = {r.info.run_name: r for r in client.search_runs([exp.experiment_id])}
        assert sorted(runs) == NAMES, launch
        nodes[launch] = {name: r.data.tags["host"] for name, r in runs.items()}
        for name, run in runs.items():
            assert run.info.status == "FINISHED", (launch, name)
            assert run.data.tags["run_key"] == ref[name].data.tags["run_key"]
            hist = {
                k: sorted((m.step, m.value) for m in client.get_metric_history(run.info.run_id, k))
                for k in run.data.metrics
            }
            want = Store(tmp_path, "basic").history(ref[name].info.run_id)
            assert without_time(hist) == without_time(want), (launch, name)
    assert set(nodes["slurm"].values()) == {"qmxc-n1", "qmxc-n2"}, nodes
    assert set(nodes["ray"].values()) == {"qmxc-head", "qmxc-n1"}, nodes
    print(f"\nnodes: {nodes}")
