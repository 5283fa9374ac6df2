"""The experiment layer end to end: real `src/main.py` sweeps (basic, joblib and submitit_local
launchers) into temporary SQLite MLflow stores; what each run logs; resuming a run killed with
SIGKILL or SIGTERM in the same MLflow run; skipping finished runs; resume=never; failed runs;
wrong tracking URIs.

Every subprocess pays Python + MLflow start-up (seconds), so independent ones run concurrently
and the tests share the stores of a few session-scoped sweeps.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from qmax import choices
from qmax.envs import cartpole
from qmax.experiment import identity, runner, tracking
from qmax.experiment.config import QmaxConfig, as_plain
from qmax.method.backends import evaluate as evaluate_greedy
from qmax.method.evaluate import evaluate
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel
from sweeps import (
    CORE,
    LONG,
    LONG_ITERATIONS,
    NAMES,
    ROOT,
    SMOKE,
    SMOKE_EPISODES,
    SMOKE_ITERATIONS,
    SMOKE_PROBE,
    SMOKE_STEPS,
    Store,
    finish,
    kill_after,
    main,
    start,
    sweep_args,
    uri_of,
    without_time,
)  # fmt: skip

CARTPOLE_SHAPE = {
    "state_dim": 4,
    "n_actions": 2,
}  # the paper's network: 4 state variables, 2 actions


# -- the shared sweeps ----------------------------------------------------------------------------
@dataclass
class Sweeps:
    store: Path  # one SQLite store; each launch below writes its own MLflow experiment
    cache: Path
    outputs: dict[str, tuple[int, str]]

    def of(self, launch: str) -> Store:
        return Store(self.store, f"qmax-{launch}")

    def sweep_dir(self, launch: str) -> Path:
        return self.store / launch


@pytest.fixture(scope="session")
def sweeps(tmp_path_factory) -> Sweeps:
    """Concurrently, into one fresh store: the smoke sweep mode=baseline,max x seed=0,1 with the
    basic and the joblib launcher (2 parallel jobs; the store given by MLFLOW_TRACKING_URI), one
    of its jobs with submitit_local, and a run whose artifact folder cannot be written."""
    root = tmp_path_factory.mktemp("sweeps")
    s = Sweeps(root, root / "cache", {})
    (root / "blocker").write_text("a file where the artifacts' folder should be")
    MlflowClient(tracking_uri=uri_of(root)).create_experiment(
        "qmax-failing", artifact_location=(root / "blocker" / "art").as_uri()
    )
    grid = [*SMOKE, "mode=baseline,max", "seed=0,1"]
    submitit_job = [*SMOKE, "mode=max", "seed=1", "hydra/launcher=submitit_local"]

    def args(launch: str, *overrides: str) -> list[str]:
        return [
            *overrides, f"tracking.experiment=qmax-{launch}", f"dataset.cache_dir={s.cache}",
            f"hydra.sweep.dir={s.sweep_dir(launch)}", f"hydra.run.dir={s.sweep_dir(launch)}",
        ]  # fmt: skip

    uri = f"tracking.uri={uri_of(root)}"
    procs = {
        "basic": start(args("basic", "-m", *grid, "hydra/launcher=basic", uri)),
        "joblib": start(
            args("joblib", "-m", *grid, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"),
            MLFLOW_TRACKING_URI=uri_of(root),
        ),
        "submitit": start(args("submitit", "-m", *submitit_job, uri)),
        "failing": start(args("failing", *SMOKE, uri)),
    }
    s.outputs = {name: finish(p) for name, p in procs.items()}
    return s


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "joblib", "submitit"])
def test_sweep_exits_cleanly(sweeps, launcher):
    rc, out = sweeps.outputs[launcher]
    assert rc == 0, out[-3000:]
    marker = {
        "basic": "Launching 4 jobs locally",
        "joblib": "Joblib.Parallel(n_jobs=2",
        "submitit": "Submitit 'local' sweep output dir",
    }[launcher]
    assert marker in out, out[-3000:]  # the launcher asked for is the one that ran
    assert "Traceback" not in out and "database is locked" not in out, out[-3000:]


@pytest.mark.slow
def test_basic_sweep_makes_one_finished_run_per_job_with_tags_and_params(sweeps):
    runs = sweeps.of("basic").by_name()
    assert sorted(runs) == sorted(NAMES)
    sweep_dir = str(sweeps.sweep_dir("basic").resolve())
    jobs = set()
    for name, run in runs.items():
        tags, params = run.data.tags, run.data.params
        mode, seed = name.split(",")[1].split("=")[1], name.split(",")[2].split("=")[1]
        assert run.info.status == "FINISHED"
        assert tags["mode"] == mode and tags["seed"] == seed and tags["dynamics"] == "equations"
        assert tags["sweep"] == sweep_dir
        assert tags["code_version"] == identity.code_version()
        assert len(tags["run_key"]) == 16 and tags["git_commit"]
        jobs.add(tags["job"])
        assert params["mode"] == mode and params["seed"] == seed
        assert params["rollout.horizon"] == "30" and params["rollout.gamma"] == "0.99"
        assert params["iterations"] == str(SMOKE_ITERATIONS)
        assert params["dataset.cache_dir"] == str(sweeps.cache)
    assert jobs == {"0", "1", "2", "3"}
    assert len({r.data.tags["run_key"] for r in runs.values()}) == 4


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_every_iteration_logs_every_metric_once_in_one_call(sweeps, launcher):
    store = sweeps.of(launcher)
    runs = store.by_name()
    assert sorted(runs) == sorted(NAMES)
    steps = list(range(SMOKE_ITERATIONS))
    for run in runs.values():
        assert run.info.status == "FINISHED"
        hist = store.history(run.info.run_id)
        for key in CORE:
            assert [s for s, _ in hist[key]] == steps, (run.info.run_name, key)
        assert [s for s, _ in hist["greedy_changed"]] == steps[1:]
        assert "model_survival" not in hist  # eval.survival=null: not under the true equations
        assert all(v >= 0 for _, v in hist["time_iteration_s"])
        # one log_batch per iteration: all of a step's metrics carry one timestamp
        assert all(len(ts) == 1 for ts in store.timestamps(run.info.run_id).values())


@pytest.mark.slow
def test_launchers_give_the_same_numbers(sweeps):
    basic, joblib, submitit = sweeps.of("basic"), sweeps.of("joblib"), sweeps.of("submitit")
    a, b, c = basic.by_name(), joblib.by_name(), submitit.by_name()
    assert sorted(b) == sorted(a)
    assert list(c) == ["experiment=smoke,mode=max,seed=1"]
    for name in a:
        assert a[name].data.tags["run_key"] == b[name].data.tags["run_key"]
        assert without_time(joblib.history(b[name].info.run_id)) == without_time(
            basic.history(a[name].info.run_id)
        ), name
    name = "experiment=smoke,mode=max,seed=1"
    assert c[name].info.status == "FINISHED"
    assert c[name].data.tags["sweep"] == str(sweeps.sweep_dir("submitit").resolve())
    assert c[name].data.tags["job"] == "0"
    assert without_time(submitit.history(c[name].info.run_id)) == without_time(
        basic.history(a[name].info.run_id)
    )


@pytest.mark.slow
def test_checkpoints_load_into_plain_torch_and_reproduce_the_logged_policy(sweeps, tmp_path):
    store = sweeps.of("basic")
    run = store.by_name()["experiment=smoke,mode=max,seed=0"]
    hist = store.history(run.info.run_id)
    backend = run.data.params["backend"]
    states = cartpole.reset_states(2000, torch.Generator().manual_seed(1)) * 20  # wide spread
    start_states = cartpole.reset_states(SMOKE_EPISODES, torch.Generator().manual_seed(0))
    for i in range(SMOKE_ITERATIONS):
        sd = store.load(run.info.run_id, f"checkpoints/q_iter_{i:03d}.pt", tmp_path / str(i))
        assert sorted(sd) == ["0.bias", "0.weight", "2.bias", "2.weight"]
        module = torch.nn.Sequential(
            torch.nn.Linear(5, 64), torch.nn.ReLU(), torch.nn.Linear(64, 1)
        )
        module.load_state_dict(sd)  # strict: exactly these keys and shapes
        net = QNetwork((64,), "relu", torch.Generator().manual_seed(0), **CARTPOLE_SHAPE)
        net.load_state_dict(sd)
        with torch.no_grad():
            q = torch.cat(
                [
                    module(torch.cat((states, torch.full((len(states), 1), float(a))), 1).float())
                    for a in (0, 1)
                ],
                dim=1,
            )  # (N, 2)
        clear = (q[:, 1] - q[:, 0]).abs() > 1e-4  # leave out float ties between the two paths
        assert clear.float().mean() > 0.9
        assert torch.equal((q[:, 1] > q[:, 0]).long()[clear], net.greedy(states)[clear])
        # the greedy policy of Q_i, evaluated again, gives iteration i's logged numbers
        ev = evaluate_greedy(cartpole.ENV, net, start_states, SMOKE_STEPS, backend)
        assert ev.success_rate == hist["success_rate"][i][1]
        assert ev.mean_episode_length == hist["mean_episode_length"][i][1]
        ev_torch = evaluate(
            net.greedy, EquationsModel(cartpole.ENV), start_states, SMOKE_STEPS, success="survive"
        )
        assert ev_torch.success_rate == hist["success_rate"][i][1]
        assert ev_torch.mean_episode_length == hist["mean_episode_length"][i][1]


@pytest.mark.slow
def test_probe_hydra_and_resume_artifacts(sweeps, tmp_path):
    store = sweeps.of("basic")
    for name, run in store.by_name().items():
        rid = run.info.run_id
        grid = store.load(rid, "probe/grid.npz", tmp_path / rid)
        assert grid["values"].shape == (SMOKE_PROBE,)
        assert grid["values"][[0, -1]].tolist() == pytest.approx([-0.2095, 0.2095])
        assert str(grid["variable"]) == "theta" and "pole angle" in str(grid["label"])
        assert grid["actions"].tolist() == [0, 1]
        assert grid["action_names"].tolist() == ["push left", "push right"]
        probes = [
            store.load(rid, f"probe/probe_iter_{i:03d}.npz", tmp_path / rid)["targets"]
            for i in range(SMOKE_ITERATIONS)
        ]
        for p in probes:
            assert p.shape == (2, SMOKE_PROBE) and p.dtype == np.float32
        if "mode=max" in name:  # the running max: probe targets never decrease
            assert all((b >= a).all() for a, b in zip(probes, probes[1:], strict=False))
        files = {a.path for a in store.client.list_artifacts(rid, "hydra")}
        assert {"hydra/config.yaml", "hydra/overrides.yaml", "hydra/hydra.yaml"} <= files
        checkpoints = store.client.list_artifacts(rid, "checkpoints")
        assert len(checkpoints) == SMOKE_ITERATIONS
        assert store.load(rid, choices.RESUME_ARTIFACT, tmp_path / rid)["next_iteration"] >= 2


@pytest.mark.slow
def test_relaunching_a_finished_sweep_skips_every_job(sweeps):
    store = sweeps.of("basic")
    before = {r.info.run_id for r in store.runs()}
    rc, out = main(
        [
            "-m", *SMOKE, "mode=baseline,max", "seed=0,1", "hydra/launcher=basic",
            f"tracking.uri={uri_of(sweeps.store)}", "tracking.experiment=qmax-basic", f"dataset.cache_dir={sweeps.cache}",
            f"hydra.sweep.dir={sweeps.store / 'relaunch'}",
        ]
    )  # fmt: skip
    assert rc == 0, out[-3000:]
    assert out.count("skip experiment=smoke,mode=") == 4, out[-3000:]
    assert "iter " not in out  # no work
    assert {r.info.run_id for r in store.runs()} == before
    # the sweep ends with its runs (the skipped ones belong to it), the UI's page and what next
    relaunch = str((sweeps.store / "relaunch").resolve())
    assert f"sweep {relaunch}: 4 runs (4 FINISHED)" in out, out[-3000:]
    for m in ("baseline", "max"):
        for seed in (0, 1):
            assert f"experiment=smoke,mode={m},seed={seed} FINISHED" in out, out[-3000:]
    exp_id = store.client.get_experiment_by_name("qmax-basic").experiment_id
    assert f"#/experiments/{exp_id}?workflowType=machine_learning" in out
    assert f"next: python src/analyze.py --experiment qmax-basic --sweep '{relaunch}'" in out


# -- kill and resume ------------------------------------------------------------------------------
@pytest.mark.slow
def test_killed_runs_continue_in_the_same_mlflow_run(tmp_path):
    """SIGKILL (left RUNNING) and SIGTERM (ended KILLED) after iteration 2; the relaunched sweep
    finishes both in their own MLflow runs, with the metric history of uninterrupted runs (run
    meanwhile into another experiment of the same store)."""
    reference = start(sweep_args(tmp_path, "reference", *LONG, "seed=0,1"))
    results: dict[int, tuple[int, str, bool]] = {}

    def launch(seed: int, sig: int) -> None:
        args = [
            *LONG, f"seed={seed}", f"tracking.uri={uri_of(tmp_path)}",
            "tracking.experiment=killed", f"dataset.cache_dir={tmp_path / 'cache'}",
            f"hydra.run.dir={tmp_path / f'run{seed}'}",
        ]  # fmt: skip
        results[seed] = kill_after(args, "iter   2/", sig)

    threads = [
        threading.Thread(target=launch, args=(0, signal.SIGKILL)),
        threading.Thread(target=launch, args=(1, signal.SIGTERM)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()

    store = Store(tmp_path, "killed")
    runs = {int(r.data.tags["seed"]): r for r in store.runs()}
    assert sorted(runs) == [0, 1]
    for seed, (rc, out, sent) in results.items():
        assert sent, out[-3000:]
        assert rc != 0, out[-3000:]
        steps = len(store.history(runs[seed].info.run_id)["target_mean"])
        # the line comes before iteration 2 is logged: 2 or 3 logged iterations
        assert 2 <= steps < LONG_ITERATIONS, f"seed {seed}: {steps} steps logged, not mid-run"
    assert results[0][0] == -signal.SIGKILL
    assert runs[0].info.status == "RUNNING"  # nobody could end it
    assert runs[1].info.status == "KILLED"
    assert "terminated by SIGTERM" in results[1][1] and "ends KILLED" in results[1][1]

    # the relaunched sweep: seeds 0 and 1 continue, seed 2 (never started) runs
    rc, out = main(sweep_args(tmp_path, "killed", *LONG, "seed=0,1,2"))
    assert rc == 0, out[-3000:]
    assert out.count("resume experiment=smoke") == 2, out[-3000:]
    assert out.count("continuing at iteration 2") + out.count("continuing at iteration 3") == 2
    rc, ref_out = finish(reference)
    assert rc == 0, ref_out[-3000:]

    ref = Store(tmp_path, "reference")
    after = {int(r.data.tags["seed"]): r for r in store.runs()}
    ref_runs = {int(r.data.tags["seed"]): r for r in ref.runs()}
    assert after[0].info.run_id == runs[0].info.run_id  # the same MLflow runs
    assert after[1].info.run_id == runs[1].info.run_id
    assert sorted(after) == [0, 1, 2] and after[2].info.status == "FINISHED"
    for seed in (0, 1):
        rid = after[seed].info.run_id
        assert after[seed].info.status == "FINISHED"
        assert after[seed].data.tags["run_key"] == ref_runs[seed].data.tags["run_key"]
        resumed = store.history(rid)
        assert all([s for s, _ in resumed[k]] == list(range(LONG_ITERATIONS)) for k in CORE), (
            "a metric point is missing or doubled"
        )
        assert without_time(resumed) == without_time(ref.history(ref_runs[seed].info.run_id))
        assert len(store.client.list_artifacts(rid, "checkpoints")) == LONG_ITERATIONS


@pytest.mark.slow
def test_a_failing_run_ends_failed_with_its_message_on_the_terminal(sweeps):
    """The experiment's artifact folder lies under a plain file, so the first artifact fails."""
    rc, out = sweeps.outputs["failing"]
    assert rc != 0
    assert "Not a directory" in out and "ends FAILED" in out, out[-3000:]
    assert [r.info.status for r in sweeps.of("failing").runs()] == ["FAILED"]


# -- in-process: the runner itself (no start-up cost) ---------------------------------------------
@pytest.fixture(scope="module")
def compose_cfg():
    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(ROOT))
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        yield lambda *overrides: compose(config_name="config", overrides=list(overrides))


def test_resume_never_makes_a_new_run(compose_cfg, tmp_path):
    base = [*SMOKE, f"tracking.uri={uri_of(tmp_path)}", f"dataset.cache_dir={tmp_path / 'c'}"]
    job = runner.JobInfo(name="experiment=smoke")
    first = runner.run(compose_cfg(*base), job)
    assert runner.run(compose_cfg(*base), job) == first  # skipped: FINISHED
    again = runner.run(compose_cfg(*base, "resume=never"), job)
    assert again != first
    store = Store(tmp_path)
    runs = store.runs()
    assert sorted(r.info.run_id for r in runs) == sorted([first, again])
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert without_time(store.history(again)) == without_time(store.history(first))


def test_default_store_is_the_projects_sqlite_file(monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking.resolve_uri(None, ROOT) == f"sqlite:///{ROOT}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://mlflow.example:5000")
    assert tracking.resolve_uri(None, ROOT) == "http://mlflow.example:5000"
    assert tracking.resolve_uri("sqlite:////x/y.db", ROOT) == "sqlite:////x/y.db"


@pytest.mark.parametrize(
    ("uri", "words"),
    [
        ("foo://bar", ["'foo://bar'", "unknown scheme 'foo'"]),
        (
            "sqlite:////nonexistent/folder/mlflow.db",
            ["nonexistent/folder/mlflow.db", "does not exist"],
        ),
        ("http://127.0.0.1:9", ["'http://127.0.0.1:9'", "Connection refused"]),
    ],
)
def test_a_wrong_tracking_uri_fails_fast_before_any_work(compose_cfg, tmp_path, uri, words):
    cfg = compose_cfg(*SMOKE, f"tracking.uri={uri}", f"dataset.cache_dir={tmp_path / 'cache'}")
    t0 = time.perf_counter()
    with pytest.raises(tracking.TrackingError) as err:
        runner.run(cfg)
    assert time.perf_counter() - t0 < 15
    for word in words:
        assert word in str(err.value)
    assert not (tmp_path / "cache").exists()  # no dataset collected


def test_a_busy_server_is_asked_again_and_a_silent_one_fails_with_the_reason(monkeypatch):
    """A server that accepts connections but does not answer in time (busy) is asked
    CHECK_ATTEMPTS times, then the check fails naming the timeout; a refused connection is
    not retried."""
    import socket

    monkeypatch.setattr(tracking, "CHECK_TIMEOUT_S", 1)
    monkeypatch.setattr(tracking, "CHECK_ATTEMPTS", 3)
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(16)
    accepted = []

    def hold() -> None:  # accept every connection, answer none
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            accepted.append(conn)

    threading.Thread(target=hold, daemon=True).start()
    uri = f"http://127.0.0.1:{listener.getsockname()[1]}"
    t0 = time.perf_counter()
    with pytest.raises(tracking.TrackingError, match="did not answer in time"):
        tracking.connect(uri, "busy")
    took = time.perf_counter() - t0
    listener.close()
    assert len(accepted) == 3, len(accepted)
    assert 2.5 < took < 30, took
    refused = socket.socket()
    refused.bind(("127.0.0.1", 0))
    port = refused.getsockname()[1]
    refused.close()  # nothing listens there now
    t0 = time.perf_counter()
    with pytest.raises(tracking.TrackingError, match="Connection refused"):
        tracking.connect(f"http://127.0.0.1:{port}", "refused")
    assert time.perf_counter() - t0 < 5


def test_run_key_is_the_computation_not_where_it_is_logged(compose_cfg):
    def key(*overrides: str) -> str:
        return identity.run_key(as_plain(compose_cfg(*SMOKE, *overrides)))

    base = key()
    assert base == key("tracking.uri=sqlite:////elsewhere/mlflow.db", "tracking=server")
    assert base == key("resume=never", "dataset.cache_dir=/tmp/other", "tracking.experiment=x")
    assert len({base, key("seed=1"), key("mode=baseline"), key("rollout.horizon=31")}) == 4


@pytest.mark.slow
def test_joblib_sweep_over_environments_logs_every_metric(tmp_path):
    # -m env=acrobot,mountaincar mode=baseline,max with joblib: one MLflow experiment per env
    # (tracking.experiment defaults to qmax-${env.name}), 3-action probes, every core metric.
    rc, out = main(
        [
            "-m", *SMOKE, "env=acrobot,mountaincar", "mode=baseline,max", "hydra/launcher=joblib",
            "hydra.launcher.n_jobs=2", f"tracking.uri={uri_of(tmp_path)}",
            f"hydra.sweep.dir={tmp_path / 'sweep'}", f"dataset.cache_dir={tmp_path / 'cache'}",
        ]
    )  # fmt: skip
    assert rc == 0, out[-3000:]
    client = MlflowClient(uri_of(tmp_path))
    for name in ("acrobot", "mountaincar"):
        exp = client.get_experiment_by_name(f"qmax-{name}")
        runs = client.search_runs([exp.experiment_id])
        assert sorted(r.data.tags["mode"] for r in runs) == ["baseline", "max"]
        for r in runs:
            assert r.info.status == "FINISHED" and r.data.tags["env"] == name
            assert set(CORE) <= set(r.data.metrics)
            hist = client.get_metric_history(r.info.run_id, "success_rate")
            assert [m.step for m in hist] == list(range(SMOKE_ITERATIONS))
            local = client.download_artifacts(
                r.info.run_id, "probe/probe_iter_000.npz", str(tmp_path)
            )
            assert np.load(local)["targets"].shape == (3, SMOKE_PROBE)
