"""Sweeps across nodes on the multi-node test bed (``scripts/netns_cluster.sh``: three nodes as
network namespaces on a private bridge; an MLflow server, slurmctld and a Ray head on
``qmxc-head``, slurmd on ``qmxc-n1`` and ``qmxc-n2``, a Ray worker on ``qmxc-n1``). From the head
node, the smoke sweep seed=0-3 through ``submitit_slurm`` and through Ray into the one server:
every run FINISHED, tagged with the node it ran on (both Slurm nodes, both Ray nodes used), with
the basic launcher's histories (run here into a SQLite store).

The test bed is used when it is up; brought up (and down again afterwards) when this runs as
root with network namespaces and the Slurm packages; otherwise the test skips with the reason.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from test_sweep import SMOKE, Store, finish, start, sweep_args, without_time

pytestmark = [pytest.mark.slow, pytest.mark.long]

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "netns_cluster.sh"
SEEDS = "seed=0,1,2,3"
NAMES = [f"experiment=smoke,seed={s}" for s in range(4)]


def _script(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = {**os.environ, "QMAX_VENV": str(Path(sys.executable).parents[1])}
    try:
        return subprocess.run(
            [str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired as err:
        return subprocess.CompletedProcess(args, 124, "", f"no answer in {err.timeout}s")


def _why_not() -> str | None:
    if os.geteuid() != 0:
        return "the multi-node test bed needs root (network namespaces, a bridge, daemons)"
    if shutil.which("ip") is None or subprocess.run(["ip", "netns", "list"]).returncode != 0:
        return "no network namespaces here (`ip netns` fails)"
    if not Path("/usr/sbin/slurmctld").exists():
        return "Slurm is not installed (apt-get install slurm-wlm slurmdbd munge mariadb-server)"
    return None


@pytest.fixture(scope="module")
def bed():
    """The test bed's client variables (``netns_cluster.sh env``), or a skip saying why not."""
    started = False
    if _script("status").returncode != 0:
        why = _why_not()
        if why:
            pytest.skip(why)
        up = _script("up", timeout=600)
        started = True
        if up.returncode != 0:
            _script("down", timeout=180)
            pytest.skip(f"scripts/netns_cluster.sh up failed: {(up.stderr or up.stdout)[-500:]}")
    out = _script("env").stdout
    env = dict(kv.split("=", 1) for line in out.splitlines() for kv in line.split()[1:])
    yield env
    if started:
        _script("down", timeout=180)


def on_head(bed: dict, args: list[str]) -> subprocess.Popen:
    """``src/main.py ARGS`` on the head node (its namespace), with the test bed's variables."""
    env = {
        **os.environ,
        **bed,
        "PYTHONUNBUFFERED": "1",
        "QMAX_VENV": str(Path(sys.executable).parents[1]),
    }
    env.pop("MLFLOW_TRACKING_URI", None)
    env.pop("RAY_ADDRESS", None)
    return subprocess.Popen(
        [str(SCRIPT), "exec", "qmxc-head", sys.executable, "src/main.py", *args],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def job_logs(sweep_dir: Path) -> str:
    """The tails of a sweep's job logs (Slurm jobs' stdout and stderr, Hydra's job logs): a job's
    one-line error (exit status 2) goes to its log, not to the launcher's output."""
    logs = sorted(sweep_dir.glob(".submitit/*/*_log.*")) + sorted(sweep_dir.glob("*/*.log"))
    return "".join(f"\n--- {p.relative_to(sweep_dir)}:\n{p.read_text()[-1500:]}" for p in logs)


def test_sweeps_across_nodes_through_slurm_and_ray_give_the_basic_launchers_numbers(bed, tmp_path):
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
