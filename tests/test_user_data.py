"""The user's own data (DESIGN 6.4): a schema .npz written by a script that is not the project's
and a real local Minari dataset train through the real runner; every bad file is refused with a
message naming the array and the problem, before any MLflow store, run or cache exists; env=none
runs on a learned model with a learned reward and termination and no simulator."""

import subprocess
import sys
from pathlib import Path

import gymnasium
import mlflow
import numpy as np
import pytest
import torch

from conftest import ROOT, compose_config, typed_config
from qmax import analysis
from qmax.data import Transitions, episode_starts, user_data
from qmax.experiment.config import ConfigError, validate
from qmax.experiment.runner import JobInfo, run
from qmax.models import learned

# A learned model small enough for tests (its numbers are not a result).
TINY_MODEL = [
    "dynamics=learned",
    "dynamics.members=2",
    "dynamics.hidden=[16]",
    "dynamics.max_epochs=30",
    "dynamics.patience=5",
]


@pytest.fixture(scope="module")
def episodes_npz(tmp_path_factory) -> Path:
    """2,000 random-policy CartPole-v1 transitions saved by examples/gymnasium_to_npz.py (which
    imports only gymnasium and numpy), in a real subprocess."""
    out = tmp_path_factory.mktemp("user") / "cartpole.npz"
    subprocess.run(
        [sys.executable, str(ROOT / "examples/gymnasium_to_npz.py"), "--transitions", "2000",
         "--out", str(out)],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return out


def arrays_of(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def overrides(tmp_path: Path, *extra: str) -> list[str]:
    return [
        "experiment=smoke",
        "iterations=2",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
        f"dataset.cache_dir={tmp_path}/cache",
        *extra,
    ]


def finished_runs(tmp_path: Path, experiment: str) -> list:
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    exp = client.get_experiment_by_name(experiment)
    return [] if exp is None else client.search_runs([exp.experiment_id])


# -- the schema ----------------------------------------------------------------------------------
def test_a_schema_file_loads_as_written(episodes_npz):
    raw = arrays_of(episodes_npz)
    tr = user_data.load_file(episodes_npz, n_actions=2, min_rows=10)
    assert len(tr) == 2000 and tr.s_t.dtype == torch.float64 and tr.a_t.dtype == torch.int64
    assert torch.equal(tr.s_t, torch.from_numpy(raw["s_t"].astype(np.float64)))
    assert torch.equal(tr.s_tp1, torch.from_numpy(raw["s_tp1"].astype(np.float64)))
    assert torch.equal(tr.r_t, torch.ones(2000, dtype=torch.float64))  # Gymnasium's reward
    assert torch.equal(tr.terminal_t, torch.from_numpy(raw["terminal_t"]))
    # the file's episode starts are used as given, and agree with the inferred ones here
    assert torch.equal(episode_starts(tr), torch.from_numpy(raw["episode_start"]))
    inferred = Transitions(tr.s_t, tr.a_t, tr.r_t, tr.s_tp1, tr.terminal_t)
    assert torch.equal(episode_starts(inferred), episode_starts(tr))
    first = user_data.load_file(episodes_npz, n_actions=2, min_rows=10, limit=500)
    assert len(first) == 500 and torch.equal(first.s_t, tr.s_t[:500])


def _bad(raw: dict[str, np.ndarray], case: str) -> dict[str, np.ndarray]:
    a = dict(raw)
    if case == "missing":
        del a["r_t"]
    elif case == "shape":
        a["a_t"] = a["a_t"][:-1]
    elif case == "dtype":
        a["a_t"] = a["a_t"].astype(np.float64)
    elif case == "terminal_dtype":
        a["terminal_t"] = a["terminal_t"].astype(np.int64)
    elif case == "nan":
        a["s_tp1"] = a["s_tp1"].copy()
        a["s_tp1"][7, 2] = np.nan
    elif case == "inf":
        a["r_t"] = a["r_t"].copy()
        a["r_t"][3] = np.inf
    elif case == "action":
        a["a_t"] = a["a_t"].copy()
        a["a_t"][11] = 2
    elif case == "few_rows":
        a = {k: v[:20] for k, v in a.items()}
    elif case == "widths":
        a["s_tp1"] = a["s_tp1"][:, :3]
    elif case == "state_dim":
        a["s_t"], a["s_tp1"] = a["s_t"][:, :3], a["s_tp1"][:, :3]
    elif case == "reward_formula":
        pass  # Gymnasium's reward of 1 per step is not cart-pole's shaped formula
    return a


BAD_FILES = [
    ("missing", "missing array(s) ['r_t']"),
    ("shape", "array a_t has shape (1999,), expected (N,) with N = 2000"),
    ("dtype", "array a_t has dtype float64, expected integers"),
    ("terminal_dtype", "array terminal_t has dtype int64, expected bool"),
    ("nan", "array s_tp1 has 1 non-finite value(s) (NaN or inf), the first in row 7"),
    ("inf", "array r_t has 1 non-finite value(s) (NaN or inf), the first in row 3"),
    ("action", "array a_t has action 2 in row 11, outside [0, 2)"),
    ("few_rows", "20 transitions, fewer than the 100 the fit needs (fit.batch_size"),
    ("widths", "s_t and s_tp1 have different widths (4 and 3 state variables)"),
    ("state_dim", "array s_t has 3 state variables, env=cartpole has 4"),
    ("reward_formula", "array r_t is not env=cartpole's reward formula"),
]


@pytest.mark.parametrize(("case", "message"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_a_bad_file_is_refused_before_any_run_or_cache(tmp_path, episodes_npz, case, message):
    path = tmp_path / "bad.npz"
    np.savez(path, **_bad(arrays_of(episodes_npz), case))
    cfg = compose_config(*overrides(tmp_path, "dataset=file", f"dataset.path={path}"))
    with pytest.raises(user_data.DatasetError) as err:
        run(cfg)
    assert message in str(err.value) and str(path) in str(err.value)
    assert not (tmp_path / "mlflow.db").exists()  # the store was not even opened
    assert not (tmp_path / "cache").exists()  # and no cache was written


@pytest.mark.parametrize(
    ("content", "message"),
    [(None, "no such file"), (b"not an npz", "not a readable .npz")],
    ids=["no_file", "corrupt"],
)
def test_an_unreadable_file_is_refused(tmp_path, content, message):
    path = tmp_path / "data.npz"
    if content is not None:
        path.write_bytes(content)
    cfg = compose_config(*overrides(tmp_path, "dataset=file", f"dataset.path={path}"))
    with pytest.raises(user_data.DatasetError, match=message):
        run(cfg)
    assert not (tmp_path / "mlflow.db").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["dataset=file"], "dataset=file needs dataset.path=FILE.npz"),
        (["dataset=minari"], "dataset=minari needs dataset.id=NAMESPACE/NAME"),
        (["env=none"], "env=none is invalid with dataset=random_policy"),
        (["env=none", "dataset=file", "dataset.path=x.npz"], "dynamics=equations is invalid with env=none"),
        (["env=none", "dataset=file", "dataset.path=x.npz", "dynamics=learned",
          "dynamics.termination=known"], "dynamics.termination=known is invalid with env=none"),
        (["env=none", "dataset=file", "dataset.path=x.npz", "dynamics=learned",
          "eval.simulator=true"], "eval.simulator=true is invalid with env=none"),
        (["dataset=file", "dataset.path=x.npz", "dataset.n_actions=3"],
         "dataset.n_actions is invalid with a named env"),
    ],
    ids=["no_path", "no_id", "none_needs_data", "none_needs_learned", "none_needs_learned_termination",
         "none_has_no_simulator", "n_actions_with_env"],
)  # fmt: skip
def test_data_options_that_cannot_work_are_config_errors(extra, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        validate(compose_config(*extra))


# -- training on it ------------------------------------------------------------------------------
def test_env_none_trains_on_a_learned_model_without_a_simulator(tmp_path, episodes_npz):
    """No environment named: the data's dimensions, a learned reward and termination, and the
    offline metrics only (policy_value, model_survival), logged to a real MLflow store."""
    extra = ["env=none", "dataset=file", f"dataset.path={episodes_npz}", *TINY_MODEL]
    c = typed_config(*overrides(tmp_path, *extra))
    assert (c.dynamics.reward, c.dynamics.termination, c.eval.simulator) == (
        "learned", "learned", False,
    )  # fmt: skip
    run_id = run(compose_config(*overrides(tmp_path, *extra)), JobInfo(sweep_dir=str(tmp_path)))
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    r = client.get_run(run_id)
    assert r.info.status == "FINISHED"
    assert r.data.tags["env"] == "none" and r.data.tags["state_dim"] == "4"
    assert r.data.tags["n_actions"] == "2" and r.data.tags["dataset"] == "file"
    assert len(r.data.tags["dataset_sha256"]) == 64
    m = r.data.metrics
    assert {"policy_value", "model_survival", "target_mean", "fit_val_mse"} <= set(m)
    assert "success_rate" not in m and "mean_episode_length" not in m
    assert 0.0 <= m["model_survival"] <= 1.0
    assert 0.5 <= m["model_val_terminal_accuracy"] <= 1.0  # the classifier's held-out accuracy
    assert "policy_value_true" not in m and "model_kstep_random_counted" not in m  # no equations
    assert len(client.get_metric_history(run_id, "policy_value")) == 2
    # the analysis copes: selection by policy value, model survival on Figure 2's y axis
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    sel = analysis.select_runs(analysis.open_store(uri), uri, "qmax-none")
    report = analysis.write_report(analysis.open_store(uri), sel, tmp_path / "report")
    row = report.selection.iloc[0]
    assert row["selected_iteration"] in (0, 1) and np.isnan(row["selected_success"])
    assert set(report.correlations["y"]) == {"model_survival"}
    assert "No simulator" in (tmp_path / "report" / "summary.md").read_text()
    assert (tmp_path / "report" / "figure2_targets_success.png").stat().st_size > 0
    # a new file at the same path is new data: a new run, not a skip of the finished one
    again = run(compose_config(*overrides(tmp_path, *extra)))
    assert again == run_id  # same data: skipped
    changed = arrays_of(episodes_npz)
    changed["r_t"] = changed["r_t"] * 2
    moved = tmp_path / "same_path.npz"
    np.savez(moved, **arrays_of(episodes_npz))
    path_extra = ["env=none", "dataset=file", f"dataset.path={moved}", *TINY_MODEL]
    first = run(compose_config(*overrides(tmp_path, *path_extra)))
    np.savez(moved, **changed)
    second = run(compose_config(*overrides(tmp_path, *path_extra)))
    assert second != first


def test_a_named_env_with_a_learned_reward_accepts_other_rewards(tmp_path, episodes_npz):
    """env=cartpole names the termination bounds; the reward is learned from the logged one,
    and the simulator evaluation runs on cart-pole's equations."""
    extra = [
        "dataset=file", f"dataset.path={episodes_npz}", *TINY_MODEL, "dynamics.reward=learned",
    ]  # fmt: skip
    run_id = run(compose_config(*overrides(tmp_path, *extra)), JobInfo(sweep_dir=str(tmp_path)))
    m = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(run_id).data.metrics
    assert {"success_rate", "policy_value_true", "model_val_rmse_r"} <= set(m)
    # the report's learned-model table: the run's own logged errors and optimism
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = analysis.open_store(uri)
    experiment = client.get_experiment(client.get_run(run_id).info.experiment_id).name
    report = analysis.write_report(client, analysis.select_runs(client, uri, experiment),
                                   tmp_path / "report")  # fmt: skip
    (q,) = report.model_quality.to_dict("records")
    it = int(report.selection.iloc[0]["selected_iteration"])
    history = {k: dict((p.step, p.value) for p in client.get_metric_history(run_id, k))
               for k in ("policy_value", "policy_value_true", "model_kstep_greedy_rmse_x")}  # fmt: skip
    assert q["model_val_nmse_x"] == pytest.approx(m["model_val_nmse_x"])
    assert q["selected_model_kstep_greedy_rmse_x"] == pytest.approx(
        history["model_kstep_greedy_rmse_x"][it]
    )
    assert q["selected_optimism_mean"] == pytest.approx(
        history["policy_value"][it] - history["policy_value_true"][it]
    )
    text = (tmp_path / "report" / "summary.md").read_text()
    assert "## The learned model: its errors and its optimism" in text
    assert (tmp_path / "report" / "model_quality.csv").is_file()


def test_the_termination_classifier_learns_cartpoles_bounds(episodes_npz):
    """On held-out logged next states it reproduces terminal_t (|x| > 2.4 or |theta| > 0.2095)
    nearly always, and the learned model's steps use it."""
    data = user_data.load_file(episodes_npz, n_actions=2, min_rows=10)
    settings = learned.EnsembleSettings(
        members=1, hidden=(32, 32), activation="silu", lr=3e-3, batch_size=128, max_epochs=150,
        patience=15, val_fraction=0.2, reward="learned", termination="learned", seed=0,
    )  # fmt: skip
    ens, _, val_idx, classifier = learned.fit_ensemble(data, settings)
    errors = learned.termination_errors(classifier, data.subset(val_idx))
    assert errors["model_val_terminal_accuracy"] >= 0.97, errors
    assert errors["model_val_terminal_false_rate"] <= 0.02, errors
    env = __import__("qmax.envs", fromlist=["from_data"]).from_data(data.s_t, 2)
    step = learned.StepModel(ens, env, select="mean", reward="learned", terminal=classifier)
    tr = step(data.s_t[:300], data.a_t[:300])
    assert torch.equal(tr.terminal_t, classifier(tr.s_tp1))


# -- Minari ----------------------------------------------------------------------------------------
def make_minari_dataset(dataset_id: str, episodes: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A real Minari dataset of random-policy CartPole-v1 episodes in the local store (the env
    var MINARI_DATASETS_PATH points it at a temporary folder); returns the schema arrays."""
    import minari
    from minari.data_collector import EpisodeBuffer

    env = gymnasium.make("CartPole-v1")
    env.action_space.seed(seed)
    rows = {k: [] for k in ("s_t", "a_t", "r_t", "s_tp1", "terminal_t", "episode_start")}
    buffers = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        o, a, r, te, tr = [obs], [], [], [], []
        while True:
            act = int(env.action_space.sample())
            obs, rew, term, trunc, _ = env.step(act)
            o.append(obs), a.append(act), r.append(rew), te.append(term), tr.append(trunc)
            if term or trunc:
                break
        buffers.append(
            EpisodeBuffer(observations=np.array(o), actions=np.array(a), rewards=np.array(r),
                          terminations=np.array(te), truncations=np.array(tr))
        )  # fmt: skip
        rows["s_t"] += o[:-1]
        rows["s_tp1"] += o[1:]
        rows["a_t"] += a
        rows["r_t"] += r
        rows["terminal_t"] += te
        rows["episode_start"] += [True] + [False] * (len(a) - 1)
    minari.create_dataset_from_buffers(dataset_id, buffers, env=env, algorithm_name="random")
    return {k: np.asarray(v) for k, v in rows.items()}


@pytest.fixture()
def minari_store(tmp_path, monkeypatch) -> Path:
    pytest.importorskip("minari")
    store = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store))
    return store


def test_a_minari_dataset_loads_and_trains(tmp_path, minari_store):
    expected = make_minari_dataset("test/cartpole/random-v0", episodes=60)
    tr = user_data.load_minari("test/cartpole/random-v0", n_actions=None, min_rows=10)
    assert torch.equal(tr.s_t, torch.from_numpy(expected["s_t"].astype(np.float64)))
    assert torch.equal(tr.s_tp1, torch.from_numpy(expected["s_tp1"].astype(np.float64)))
    assert torch.equal(tr.a_t, torch.from_numpy(expected["a_t"].astype(np.int64)))
    assert torch.equal(tr.terminal_t, torch.from_numpy(expected["terminal_t"]))
    assert torch.equal(tr.episode_start, torch.from_numpy(expected["episode_start"]))
    extra = ["env=none", "dataset=minari", "dataset.id=test/cartpole/random-v0", *TINY_MODEL]
    run_id = run(compose_config(*overrides(tmp_path, *extra)))
    r = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(run_id)
    assert r.info.status == "FINISHED" and r.data.tags["dataset"] == "minari"
    assert "model_survival" in r.data.metrics


def test_an_unknown_minari_id_names_the_local_datasets(tmp_path, minari_store):
    make_minari_dataset("test/cartpole/random-v0", episodes=3)
    extra = ["env=none", "dataset=minari", "dataset.id=test/cartpole/expert-v0", *TINY_MODEL]
    with pytest.raises(user_data.DatasetError, match="test/cartpole/random-v0"):
        run(compose_config(*overrides(tmp_path, *extra)))
    assert not (tmp_path / "mlflow.db").exists()


def test_a_file_stored_in_minari_reads_back_as_the_same_transitions(
    tmp_path, minari_store, episodes_npz
):
    """examples/npz_to_minari.py (a real subprocess) puts the file's episodes into the local
    Minari store; dataset=minari then gives exactly the file's transitions (and so its runs)."""
    import os

    subprocess.run(
        [sys.executable, str(ROOT / "examples/npz_to_minari.py"), str(episodes_npz),
         "--id", "test/cartpole/from-file-v0"],
        check=True, capture_output=True, text=True, env={**os.environ},
    )  # fmt: skip
    a = user_data.load_minari("test/cartpole/from-file-v0", n_actions=2, min_rows=10)
    b = user_data.load_file(episodes_npz, n_actions=2, min_rows=10)
    for k in (*user_data.REQUIRED, *user_data.OPTIONAL):
        assert torch.equal(getattr(a, k), getattr(b, k)), k
    assert user_data.digest(a) == user_data.digest(b)
