"""A real ``mlflow server`` for the tests that need one (the claim race, basic authentication):
on 127.0.0.1 at a free port, its SQLite store and artifacts in a folder the test owns, in its
own process group, stopped through that group (nothing else on the machine is touched).

``MlflowServer(folder, auth=True)`` starts MLflow's basic-auth app (``--app-name basic-auth``)
with its own auth config (users database in ``folder``, admin password made here, default
permission NO_PERMISSIONS); that needs ``Flask-WTF`` (the ``mlflow[auth]`` extra), else the
caller skips.
"""

from __future__ import annotations

import importlib.util
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

MLFLOW_CLI = Path(sys.executable).with_name("mlflow")
START_S = 240  # a cold start imports MLflow's server (tens of seconds on a loaded 2-core machine)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def auth_available() -> str | None:
    """None when MLflow's basic-auth app can start here, else why not."""
    if importlib.util.find_spec("flask_wtf") is None:
        return "MLflow's basic-auth app needs Flask-WTF (pip install 'mlflow[auth]')"
    return None


class MlflowServer:
    """``mlflow server`` on 127.0.0.1:<free port>, store in ``folder`` (see the module doc)."""

    def __init__(self, folder: Path, auth: bool = False, workers: int = 2):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.log = folder / "server.log"
        env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
        args = [
            str(MLFLOW_CLI), "server", "--backend-store-uri", f"sqlite:///{folder / 'mlflow.db'}",
            "--artifacts-destination", str(folder / "mlartifacts"), "--host", "127.0.0.1",
            "--port", str(self.port), "--workers", str(workers),
        ]  # fmt: skip
        self.admin = ("admin", secrets.token_urlsafe(16)) if auth else None
        if auth:
            ini = folder / "basic_auth.ini"
            ini.write_text(
                "[mlflow]\n"
                "default_permission = NO_PERMISSIONS\n"
                f"database_uri = sqlite:///{folder / 'basic_auth.db'}\n"
                f"admin_username = {self.admin[0]}\n"
                f"admin_password = {self.admin[1]}\n"
                "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n"
            )
            ini.chmod(0o600)
            env["MLFLOW_AUTH_CONFIG_PATH"] = str(ini)
            env["MLFLOW_FLASK_SERVER_SECRET_KEY"] = secrets.token_hex(16)
            args += ["--app-name", "basic-auth"]
        with open(self.log, "w") as out:
            self.proc = subprocess.Popen(
                args, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                cwd=folder,
            )  # fmt: skip

    def wait_up(self, timeout: float = START_S) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mlflow server exited: {self.log.read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(f"{self.uri}/health", timeout=5) as r:
                    if r.status == 200:
                        return
            except (urllib.error.URLError, OSError):
                pass
            time.sleep(0.5)
        raise RuntimeError(
            f"mlflow server: no answer in {timeout:.0f}s: {self.log.read_text()[-3000:]}"
        )

    def stop(self) -> None:
        for sig, wait in ((signal.SIGTERM, 15.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
            if not _group_alive(self.proc.pid):
                break
        self.proc.poll()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True
