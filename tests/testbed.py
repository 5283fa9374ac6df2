"""The multi-node test bed of ``scripts/netns_cluster.sh`` for the tests that use it (its fixture
``bed`` is in ``conftest.py``, session-scoped: brought up once for all of them, down at the end
if the session brought it up). Three nodes as network namespaces on a private bridge: an MLflow
server (basic auth), slurmctld and a Ray head on ``qmxc-head``; slurmd on ``qmxc-n1`` and
``qmxc-n2``; a Ray worker on ``qmxc-n1``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "netns_cluster.sh"
LOGIN = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD")


def script(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """``scripts/netns_cluster.sh ARGS``; a run past ``timeout`` reads as exit status 124."""
    env = {**os.environ, "QMAX_VENV": str(Path(sys.executable).parents[1])}
    try:
        return subprocess.run(
            [str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired as err:
        return subprocess.CompletedProcess(args, 124, "", f"no answer in {err.timeout}s")


def why_not() -> str | None:
    """None when this machine can bring the test bed up, else why not."""
    if os.geteuid() != 0:
        return "the multi-node test bed needs root (network namespaces, a bridge, daemons)"
    if shutil.which("ip") is None or subprocess.run(["ip", "netns", "list"]).returncode != 0:
        return "no network namespaces here (`ip netns` fails)"
    if not Path("/usr/sbin/slurmctld").exists():
        return "Slurm is not installed (apt-get install slurm-wlm slurmdbd munge mariadb-server)"
    return None


def client_env() -> dict[str, str]:
    """The test bed's client variables (``netns_cluster.sh env``): SLURM_CONF, the MLflow address
    and login (MLFLOW_TRACKING_USERNAME/PASSWORD), the Ray address and token."""
    out = script("env").stdout
    return dict(kv.split("=", 1) for line in out.splitlines() for kv in line.split()[1:])


def login(bed: dict, monkeypatch) -> None:
    """This process's MLflow client logs in to the test bed's server as its clients do."""
    for key in LOGIN:
        monkeypatch.setenv(key, bed[key])


def on_head(bed: dict, args: list[str]) -> subprocess.Popen:
    """``src/main.py ARGS`` on the head node (its namespace), with the test bed's variables (the
    MLflow login among them, from the environment: never in an argument or a config value)."""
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
