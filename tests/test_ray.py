"""The Ray launcher (``hydra/launcher=ray``, the ``ray`` extra) on real Ray instances: the smoke
sweep seed=0,1 against a Ray head this test starts (``ray start --head``, the way a cluster is
joined) and on a local instance the launcher starts itself; both must give the basic launcher's
numbers. The head is stopped by the test, which then checks that none of its processes is left.

Isolation from anything else on the machine: the head gets a fresh temporary folder and free
ports (the ones Ray would otherwise take by default, too), runs in its own process group and is
stopped through that group (``ray stop`` would stop every Ray instance of the machine); the
sweeps get a fresh auth token (``RAY_AUTH_TOKEN``: Ray >= 2.61 requires one, and without it a
local instance writes ``~/.ray/auth_token``) and never see a ``RAY_ADDRESS`` of the caller.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from sweeps import SMOKE, Store, finish, start, uri_of, without_time

pytestmark = [pytest.mark.slow, pytest.mark.long]  # a Ray cluster: `make test-long`

RAY_CLI = Path(sys.executable).with_name("ray")  # the venv's `ray`: its workers use this Python
GRID = [*SMOKE, "seed=0,1"]
NAMES = ["experiment=smoke,seed=0", "experiment=smoke,seed=1"]
# the ports a head takes by default besides --port (a second Ray on the machine would clash)
HEAD_PORTS = ["ray-client-server", "dashboard", "dashboard-agent-listen", "dashboard-agent-grpc",
              "runtime-env-agent", "metrics-export", "node-manager", "object-manager"]  # fmt: skip


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def processes_of(marker: str, pgid: int | None = None) -> list[str]:
    """Live processes whose command line names ``marker`` (or in process group ``pgid``)."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            stat = (proc / "stat").read_text()
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # state, ppid, pgrp, ...
        if fields[0] != "Z" and (marker in cmd or int(fields[2]) == pgid):
            found.append(f"{proc.name}: {cmd[:120]}")
    return found


def wait_gone(marker: str, pgid: int | None = None, timeout: float = 5.0) -> list[str]:
    deadline = time.monotonic() + timeout
    while (left := processes_of(marker, pgid)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


def stop_group(pgid: int, marker: str, grace: float = 5.0) -> list[str]:
    """SIGTERM the group, SIGKILL what is still there after ``grace`` s (Ray's GCS server takes
    longer to stop); what is left then."""
    for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            break
        if not wait_gone(marker, pgid, wait):
            break
    return processes_of(marker, pgid)


class RayHead:
    """A Ray head on 127.0.0.1 with 2 CPUs, in its own temp folder and process group."""

    def __init__(self, token: str):
        self.temp_dir = tempfile.mkdtemp(prefix="qmax-ray-")  # short: Ray's socket paths
        self.port, *others = free_ports(1 + len(HEAD_PORTS))
        self.address = f"127.0.0.1:{self.port}"
        args = [
            str(RAY_CLI), "start", "--head", f"--port={self.port}", "--node-ip-address=127.0.0.1",
            f"--temp-dir={self.temp_dir}", "--num-cpus=2", "--include-dashboard=false",
            "--disable-usage-stats", *(f"--{n}-port={p}" for n, p in zip(HEAD_PORTS, others, strict=True)),
        ]  # fmt: skip
        # `ray start` returns once the head is up; its daemons stay in this new process group
        self.cli = subprocess.Popen(
            args, env=ray_env(token), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True,
        )  # fmt: skip
        self.pgid = self.cli.pid

    def wait_up(self, timeout: float = 120) -> str:
        out, _ = self.cli.communicate(timeout=timeout)
        assert self.cli.returncode == 0, out[-3000:]
        return out

    def stop(self) -> list[str]:
        if self.cli.poll() is None:
            self.cli.kill()
            self.cli.wait()
        left = stop_group(self.pgid, self.temp_dir)
        shutil.rmtree(self.temp_dir, ignore_errors=True)
        return left


def ray_env(token: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    return {**env, "RAY_AUTH_TOKEN": token, "RAY_USAGE_STATS_ENABLED": "0"}


def sweep(folder: Path, launch: str, *overrides: str, **env: str) -> subprocess.Popen:
    """The smoke sweep seed=0,1 into the store in ``folder``, experiment ``qmax-<launch>``."""
    args = [
        "-m", *GRID, *overrides, f"tracking.uri={uri_of(folder)}",
        f"tracking.experiment=qmax-{launch}", f"hydra.sweep.dir={folder / launch}",
        f"dataset.cache_dir={folder / 'cache'}",
    ]  # fmt: skip
    return start(args, **env)


def test_ray_sweeps_on_a_head_and_a_local_instance_give_the_basic_launchers_numbers(
    tmp_path, monkeypatch
):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # the sweeps' environment starts from ours
    token = secrets.token_hex(32)
    env = {"RAY_AUTH_TOKEN": token, "RAY_USAGE_STATS_ENABLED": "0"}
    local_tmp = tempfile.mkdtemp(prefix="qmax-rayl-")
    basic = sweep(tmp_path, "basic", "hydra/launcher=basic")
    local = sweep(
        tmp_path, "ray-local", "hydra/launcher=ray", f"+hydra.launcher.ray.init._temp_dir={local_tmp}",
        "+hydra.launcher.ray.init.num_cpus=2", "+hydra.launcher.ray.init.include_dashboard=false",
        **env,
    )  # fmt: skip
    head = RayHead(token)
    try:
        head.wait_up()
        on_head = sweep(
            tmp_path, "ray-head", "hydra/launcher=ray",
            f"hydra.launcher.ray.init.address={head.address}",
            "+hydra.launcher.ray.init.object_store_memory=null",  # unset for an existing cluster
            **env,
        )  # fmt: skip
        outputs = {"ray-head": finish(on_head)}
    finally:
        left = head.stop()
    outputs.update({"basic": finish(basic), "ray-local": finish(local)})
    left += wait_gone(local_tmp)  # the local instance ends with its sweep
    shutil.rmtree(local_tmp, ignore_errors=True)
    assert not left, left

    for launch, (rc, out) in outputs.items():
        assert rc == 0, f"{launch}: {out[-3000:]}"
        assert "Traceback" not in out, f"{launch}: {out[-3000:]}"
    rc, out = outputs["ray-head"]
    assert "Connecting to existing Ray cluster" in out and head.address in out, out[-3000:]
    assert "Started a local Ray instance" in outputs["ray-local"][1]

    reference = Store(tmp_path, "qmax-basic")
    ref = reference.by_name()
    assert sorted(ref) == NAMES
    for launch in ("ray-head", "ray-local"):
        store = Store(tmp_path, f"qmax-{launch}")
        runs = store.by_name()
        assert sorted(runs) == NAMES, launch
        for name, run in runs.items():
            assert run.info.status == "FINISHED", (launch, name)
            assert run.data.tags["run_key"] == ref[name].data.tags["run_key"]
            assert run.data.tags["sweep"] == str((tmp_path / launch).resolve())
            assert without_time(store.history(run.info.run_id)) == without_time(
                reference.history(ref[name].info.run_id)
            ), (launch, name)
