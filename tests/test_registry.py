"""The Model Registry (qmax.interop.registry, called by src/analyze.py) on real runs: a 2-run sweep in a
SQLite store of the test's own and on an MLflow server started for the test; one version per
run with the analysis's selection as tags, the alias on the best, no duplicates on re-analysis,
and ``models:/<name>@selected`` loaded in a fresh interpreter acting like the exported file."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import gymnasium as gym
import mlflow.pytorch
import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient

from conftest import ROOT
from qmax.interop import export, registry
from qmax.method.networks import QNetwork
from small_runs import cli, small_run

EXPERIMENT = "qmax-cartpole"
NAME = "qmax-cartpole-controller"

# In a fresh interpreter: the registered controller by alias, through both MLflow flavours.
LOAD = r"""
import json, sys
import mlflow, mlflow.pyfunc, mlflow.pytorch, numpy as np, torch
obs = np.load(sys.argv[1])
uri = "models:/" + sys.argv[2] + "@selected"
module = mlflow.pytorch.load_model(uri)
pyfunc = mlflow.pyfunc.load_model(uri)
print(json.dumps({
    "pytorch": module(torch.from_numpy(obs)).tolist(),
    "pyfunc": np.asarray(pyfunc.predict(obs)).tolist(),
    "input": str(pyfunc.metadata.get_input_schema()),
    "iteration": int(module.iteration),
    "run_id": module.run_id,
}))
"""


def _sweep(uri: str, tmp: Path) -> list[str]:
    """max mode, seeds 0 and 1: the sweep the analysis registers."""
    return [small_run(uri, tmp, "mode=max", seed=s, job=j) for j, s in enumerate((0, 1))]


def _analyze(uri: str, out: Path, *extra: str) -> str:
    """src/analyze.py's main in this process; returns what it printed."""
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = cli("analyze").main(["--tracking-uri", uri, "--out", str(out), *extra])
    assert rc == 0, buf.getvalue()
    return buf.getvalue()


def _observations(n_seeds: int = 4, steps: int = 40) -> np.ndarray:
    """CartPole-v1 observations along random-action episodes: (N, 4) float32."""
    rng, obs = np.random.default_rng(1), []
    for s in range(n_seeds):
        game = gym.make("CartPole-v1")
        o, _ = game.reset(seed=100 + s)
        for _ in range(steps):
            obs.append(o)
            o, _, terminated, _, _ = game.step(int(rng.integers(2)))
            if terminated:
                break
    return np.stack(obs)


def _versions(client) -> list:
    return sorted(client.search_model_versions(f"name = '{NAME}'"), key=lambda v: int(v.version))


def _load_by_alias(uri: str, tmp: Path) -> tuple[np.ndarray, dict]:
    obs = _observations()
    np.save(tmp / "obs.npy", obs)
    proc = subprocess.run(
        [sys.executable, "-c", LOAD, str(tmp / "obs.npy"), NAME],
        cwd=tmp, capture_output=True, text=True, timeout=180,
        env={**os.environ, "MLFLOW_TRACKING_URI": uri},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return obs, json.loads(proc.stdout.strip().splitlines()[-1])


def _exported_actions(uri: str, run_id: str, iteration: int, obs: np.ndarray, tmp: Path):
    out = tmp / f"export_{run_id}.pt"
    argv = [run_id, "--iteration", str(iteration), "--out", str(out), "--tracking-uri", uri]
    assert cli("export").main(argv) == 0
    return torch.jit.load(str(out))(torch.from_numpy(obs)).tolist()


def _check_registration(client, run_ids: list[str], report: Path) -> None:
    """Two versions with the analysis's selection as tags; the alias on the best run's."""
    sel = pd.read_csv(report / "selection.csv")
    versions = _versions(client)
    assert len(versions) == 2 and {v.run_id for v in versions} == set(run_ids)
    for v in versions:
        row = sel[sel["run_id"] == v.run_id].iloc[0]
        assert v.tags["mode"] == "max" and v.tags["seed"] == str(row["seed"])
        assert v.tags["iteration"] == str(row["selected_iteration"])
        assert v.tags["selected_by"] == "policy_value"
        assert math.isclose(float(v.tags["policy_value"]), row["selected_policy_value"])
        assert math.isclose(float(v.tags["selected_success"]), row["selected_success"])
        assert v.source == f"runs:/{v.run_id}/controller/iter_{row['selected_iteration']:03d}"
    best_run = sel.loc[sel["selected_policy_value"].idxmax(), "run_id"]  # ties: the first
    alias = client.get_model_version_by_alias(NAME, "selected")
    assert alias.run_id == best_run


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("registry")
    uri = f"sqlite:///{tmp}/mlflow.db"
    run_ids = _sweep(uri, tmp)
    _analyze(uri, tmp / "quiet", "--no-register", "--no-log")
    client = MlflowClient(tracking_uri=uri)
    unregistered = client.search_registered_models()
    printed = _analyze(uri, tmp / "report")
    return {"uri": uri, "tmp": tmp, "run_ids": run_ids, "unregistered": unregistered,
            "printed": printed, "versions": _versions(client)}  # fmt: skip


@pytest.mark.slow
def test_no_register_registers_nothing(store):
    assert store["unregistered"] == []


@pytest.mark.slow
def test_analysis_registers_each_runs_selected_policy(store):
    client = MlflowClient(tracking_uri=store["uri"])
    _check_registration(client, store["run_ids"], store["tmp"] / "report")
    assert f"registered model '{NAME}': 2 run(s), 2 new version(s)" in store["printed"]


@pytest.mark.slow
def test_second_analysis_adds_no_version(store):
    client = MlflowClient(tracking_uri=store["uri"])
    alias_before = client.get_model_version_by_alias(NAME, "selected").version
    printed = _analyze(store["uri"], store["tmp"] / "again", "--no-log")
    assert "0 new version(s)" in printed
    after = _versions(client)
    assert [(v.version, v.run_id) for v in after] == [
        (v.version, v.run_id) for v in store["versions"]
    ]
    assert client.get_model_version_by_alias(NAME, "selected").version == alias_before


@pytest.mark.slow
def test_load_by_alias_in_a_fresh_process_acts_like_the_export(store):
    obs, loaded = _load_by_alias(store["uri"], store["tmp"])
    assert "float32" in loaded["input"] and "(-1, 4)" in loaded["input"]
    exported = _exported_actions(
        store["uri"], loaded["run_id"], loaded["iteration"], obs, store["tmp"]
    )
    assert loaded["pytorch"] == loaded["pyfunc"] == exported
    assert len(set(exported)) == 2  # both actions occur among the observations


@pytest.mark.slow
def test_each_version_has_its_onnx_flavour_acting_as_the_torchscript_one(store):
    import mlflow.onnx
    import onnxruntime

    client = MlflowClient(tracking_uri=store["uri"])
    obs = np.random.default_rng(5).uniform(-0.2, 0.2, (2000, 4)).astype(np.float32)
    for v in _versions(client):
        iteration = int(v.tags["iteration"])
        assert v.tags["onnx_model"] == f"runs:/{v.run_id}/controller_onnx/iter_{iteration:03d}"
        local = client.download_artifacts(
            v.run_id, f"controller_onnx/iter_{iteration:03d}", str(store["tmp"])
        )
        model = mlflow.onnx.load_model(local)
        session = onnxruntime.InferenceSession(model.SerializeToString())
        (actions,) = session.run(["action"], {"observation": obs})
        exported = _exported_actions(store["uri"], v.run_id, iteration, obs, store["tmp"])
        assert actions.tolist() == exported


@pytest.mark.slow
def test_a_failing_onnx_export_leaves_the_registration_whole(tmp_path, monkeypatch, caplog):
    """The ONNX flavour is optional: where its export fails, the version is registered with its
    TorchScript controller and no onnx_model tag, and the log says why."""

    def broken(*args, **kwargs):
        raise RuntimeError("exporter broke")

    monkeypatch.setattr(export, "onnx_model", broken)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    small_run(uri, tmp_path, "mode=max")
    with caplog.at_level("WARNING", logger="qmax.interop.registry"):
        printed = _analyze(uri, tmp_path / "report", "--no-log")
    assert "1 new version(s)" in printed
    [version] = MlflowClient(tracking_uri=uri).search_model_versions(f"name = '{NAME}'")
    assert "onnx_model" not in version.tags and version.source.endswith(
        "controller/iter_00" + version.tags["iteration"]
    )
    assert "no ONNX flavour" in caplog.text and "exporter broke" in caplog.text


@pytest.mark.slow
def test_env_none_run_without_success_rate(tmp_path, monkeypatch):
    """A user's dataset (env=none, eval=none): no success_rate, sizes from the run's tags; the
    analysis registers it with no selected_success tag, and the registered controller is
    QNetwork.greedy on the data's states."""
    data = tmp_path / "cartpole.npz"
    subprocess.run(
        [sys.executable, str(ROOT / "examples/gymnasium_to_npz.py"), "--transitions", "1000",
         "--out", str(data)],
        check=True, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    tiny_model = ("dynamics=learned", "dynamics.members=2", "dynamics.hidden=[16]",
                  "dynamics.max_epochs=30", "dynamics.patience=5")  # fmt: skip
    run_id = small_run(
        uri, tmp_path, "env=none", "dataset=file", f"dataset.path={data}", "iterations=2",
        *tiny_model,
    )  # fmt: skip
    client = MlflowClient(tracking_uri=uri)
    assert "success_rate" not in client.get_run(run_id).data.metrics
    printed = _analyze(uri, tmp_path / "report", "--experiment", "qmax-none", "--no-log")
    assert "1 new version(s)" in printed
    [version] = client.search_model_versions("name = 'qmax-none-controller'")
    assert "selected_success" not in version.tags and version.tags["env"] == "none"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)  # where models:/ URIs are looked up
    module = mlflow.pytorch.load_model("models:/qmax-none-controller@selected")
    assert (module.env, module.obs_dim, module.n_actions) == ("none", 4, 2)
    assert list(module.action_names) == ["a0", "a1"]
    state = export.load_checkpoint(client, run_id, int(version.tags["iteration"]))
    net = QNetwork((64,), "relu", torch.Generator(), state_dim=4, n_actions=2)
    net.load_state_dict(state)
    with np.load(data) as f:
        s = torch.from_numpy(f["s_t"])
    assert torch.equal(module(s.float()), net.greedy(s))


def test_best_pick_ties_to_the_first():
    a = registry.Pick("a", "max", "0", 1, 2.0, 0.5)
    b = registry.Pick("b", "max", "1", 2, 2.0, 0.9)
    c = registry.Pick("c", "max", "2", 0, math.nan, 1.0)
    assert registry.best([c, a, b]) == a
    assert registry.best([c]) is None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def mlflow_server(tmp: Path):
    """``mlflow server`` on a free local port (SQLite backend, proxied artifacts) until the block
    ends; yields its URI."""
    port = _free_port()
    uri = f"http://127.0.0.1:{port}"
    log = open(tmp / "server.log", "w")  # noqa: SIM115 (closed below)
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--backend-store-uri",
         f"sqlite:///{tmp}/server.db", "--artifacts-destination", str(tmp / "server-artifacts"),
         "--host", "127.0.0.1", "--port", str(port), "--workers", "1"],
        cwd=tmp, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(
                    f"mlflow server did not start: {(tmp / 'server.log').read_text()}"
                )
            time.sleep(0.5)
        yield uri
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)  # the server and its workers: its own group
        try:
            proc.wait(timeout=5)  # uvicorn waits for idle keep-alive connections: not for long
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


@pytest.mark.long  # an `mlflow server` started for it: `make test-long`
@pytest.mark.slow
def test_registry_on_an_mlflow_server(tmp_path):
    with mlflow_server(tmp_path) as uri:
        run_ids = _sweep(uri, tmp_path)
        _analyze(uri, tmp_path / "report", "--no-log")
        client = MlflowClient(tracking_uri=uri)
        _check_registration(client, run_ids, tmp_path / "report")
        assert "0 new version(s)" in _analyze(uri, tmp_path / "again", "--no-log")
        assert len(_versions(client)) == 2
        obs, loaded = _load_by_alias(uri, tmp_path)
        exported = _exported_actions(uri, loaded["run_id"], loaded["iteration"], obs, tmp_path)
        assert loaded["pytorch"] == loaded["pyfunc"] == exported
