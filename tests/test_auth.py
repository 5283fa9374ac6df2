"""An authenticated MLflow server (MLflow's basic-auth app, ``mlflow server --app-name
basic-auth``, on 127.0.0.1, started by the test; default permission NO_PERMISSIONS): a launch
without a login, or with a wrong password, is refused in one line with exit status 2 and writes
nothing; credentials in the tracking address are refused before the server is asked; a sweep with
the credentials in MLflow's environment variables (MLFLOW_TRACKING_USERNAME /
MLFLOW_TRACKING_PASSWORD) runs, and the password appears in none of its params, tags or artifacts;
an experiment whose permission is granted a moment after it exists (as for a sweep's jobs racing
to create it) is waited for, not refused.

Skipped, saying why, where the basic-auth app cannot start (it needs Flask-WTF, the
``mlflow[auth]`` extra).
"""

from __future__ import annotations

import base64
import json
import secrets
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from qmax.experiment import tracking
from servers import MlflowServer, auth_available
from sweeps import CORE, SMOKE, SMOKE_ITERATIONS, main

pytestmark = [pytest.mark.slow, pytest.mark.long]

USER = "qmax-sweeper"


def _request(uri: str, path: str, body: dict, login: tuple[str, str]) -> dict:
    """POST ``body`` to the server's REST ``path`` as ``login``; its JSON answer (an HTTP error
    status raises)."""
    token = base64.b64encode(f"{login[0]}:{login[1]}".encode()).decode()
    req = urllib.request.Request(
        f"{uri}{path}", data=json.dumps(body).encode(), method="POST",
        headers={"Authorization": f"Basic {token}", "Content-Type": "application/json"},
    )  # fmt: skip
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read() or b"{}")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    why = auth_available()
    if why:
        pytest.skip(why)
    srv = MlflowServer(tmp_path_factory.mktemp("auth-server"), auth=True, workers=1)
    try:
        srv.wait_up()
        srv.user = (USER, secrets.token_urlsafe(16))
        _request(
            srv.uri, "/api/2.0/mlflow/users/create",
            {"username": srv.user[0], "password": srv.user[1]}, srv.admin,
        )  # fmt: skip
        yield srv
    finally:
        srv.stop()


def args(tmp_path: Path, uri: str, experiment: str, *extra: str) -> list[str]:
    return [
        *SMOKE, f"tracking.uri={uri}", f"tracking.experiment={experiment}",
        f"dataset.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={tmp_path / experiment}",
        f"hydra.sweep.dir={tmp_path / experiment}", *extra,
    ]  # fmt: skip


def admin_client(server, monkeypatch) -> MlflowClient:
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", server.admin[0])
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", server.admin[1])
    return MlflowClient(tracking_uri=server.uri)


def one_error_line(out: str) -> str:
    lines = [t for t in out.splitlines() if "cannot use tracking store" in t]
    assert len(lines) == 1 and "Traceback" not in out, out[-3000:]
    return lines[0]


@pytest.mark.parametrize("login", ["none", "wrong password"])
def test_a_launch_without_a_valid_login_is_refused_and_writes_nothing(
    server, tmp_path, monkeypatch, login
):
    creds = {} if login == "none" else {
        "MLFLOW_TRACKING_USERNAME": server.user[0], "MLFLOW_TRACKING_PASSWORD": "not-it",
    }  # fmt: skip
    experiment = f"refused-{login.replace(' ', '-')}"
    rc, out = main(args(tmp_path, server.uri, experiment), **creds)
    assert rc == 2, out[-3000:]
    line = one_error_line(out)
    assert "HTTP 401" in line, line
    assert ("requires a login" if login == "none" else f"user {USER!r}") in line, line
    assert "not-it" not in out
    assert admin_client(server, monkeypatch).get_experiment_by_name(experiment) is None


def test_credentials_in_the_address_are_refused_before_the_server_is_asked(server, tmp_path):
    host = server.uri.removeprefix("http://")
    rc, out = main(args(tmp_path, f"http://{USER}:sekrit-pw@{host}", "in-the-address"))
    assert rc == 2, out[-3000:]
    line = one_error_line(out)
    assert "MLFLOW_TRACKING_USERNAME" in line and "sekrit-pw" not in out, out[-3000:]
    assert "in-the-address" not in (server.folder / "server.log").read_text()


def test_an_authenticated_sweep_runs_and_logs_no_credentials(server, tmp_path, monkeypatch):
    user, password = server.user
    creds = {"MLFLOW_TRACKING_USERNAME": user, "MLFLOW_TRACKING_PASSWORD": password}
    rc, out = main(["-m", *args(tmp_path, server.uri, "authenticated"), "seed=0,1"], **creds)
    assert rc == 0, out[-3000:]
    assert password not in out
    client = admin_client(server, monkeypatch)
    exp = client.get_experiment_by_name("authenticated")
    runs = client.search_runs([exp.experiment_id])
    assert sorted(r.data.tags["seed"] for r in runs) == ["0", "1"]
    for run in runs:
        rid = run.info.run_id
        assert run.info.status == "FINISHED"
        for key in CORE:
            steps = [m.step for m in client.get_metric_history(rid, key)]
            assert steps == list(range(SMOKE_ITERATIONS)), key
        logged = json.dumps([run.data.params, run.data.tags])
        assert password not in logged and user not in json.dumps(run.data.params)
        local = Path(client.download_artifacts(rid, "", str(tmp_path / rid)))
        for path in [*local.rglob("*")]:
            if path.is_file() and path.suffix in (".yaml", ".log", ".json", ".txt"):
                assert password not in path.read_text(errors="replace"), path


def test_an_experiment_whose_permission_comes_a_moment_late_is_waited_for(server, monkeypatch):
    """MLflow's basic-auth app grants an experiment's creator its permission after the request
    that created it, so a sweep's other jobs (same user, all starting together) are refused the
    experiment (HTTP 403) for a moment. Here that moment is made long: the admin creates the
    experiment and grants the user EDIT 1.5 s later; connecting as the user in between waits for
    the grant. An experiment whose permission never comes is still refused, in one line."""
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", server.user[0])
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", server.user[1])
    late, never = (f"{what}-{secrets.token_hex(4)}" for what in ("granted-late", "never-granted"))
    ids = {
        name: _request(
            server.uri, "/api/2.0/mlflow/experiments/create", {"name": name}, server.admin
        )["experiment_id"]
        for name in (late, never)
    }
    # the auth app's routes need its extra (Flask-WTF): imported where the server runs
    from mlflow.server.auth.routes import GRANT_USER_PERMISSION

    grant = threading.Timer(1.5, _request, (
        server.uri, GRANT_USER_PERMISSION,
        {"username": USER, "resource_type": "experiment", "resource_id": ids[late],
         "permission": "EDIT"}, server.admin,
    ))  # fmt: skip
    started = time.monotonic()
    grant.start()
    try:
        _, experiment_id = tracking.connect(server.uri, late)
    finally:
        grant.join()
    assert experiment_id == ids[late]
    assert time.monotonic() - started >= 1.5
    with pytest.raises(tracking.TrackingError, match=f"user {USER!r} lacks the permission"):
        tracking.connect(server.uri, never)
