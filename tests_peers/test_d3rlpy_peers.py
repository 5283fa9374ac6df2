"""The peers' side, in .venv-peers (``make peers-test``; the main ``make test`` never collects
this folder): our transitions become d3rlpy 2.8.1's ``MDPDataset`` with the same episodes and
exactly the same transitions, training saves a greedy TorchScript policy per checkpoint with a
manifest, and ``save_policy`` is d3rlpy's own greedy ``predict``."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

import d3rlpy_peers as dp  # noqa: E402

d3rlpy = pytest.importorskip("d3rlpy", reason="the peers' tests run in .venv-peers (make peers)")
from d3rlpy.dataset import BasicTransitionPicker  # noqa: E402

# the project's own environment, which writes a real export (make peers-test makes it)
QMAX_PYTHON = Path(os.environ.get("QMAX_PYTHON", ROOT / ".venv" / "bin" / "python"))


def write_export(folder: Path, arrays: dict[str, np.ndarray], n_actions: int = 2) -> Path:
    """An export as ``python src/peers.py export`` writes it (arrays + identity)."""
    folder.mkdir(parents=True, exist_ok=True)
    np.savez(folder / "transitions.npz", **arrays)
    sha = hashlib.sha256((folder / "transitions.npz").read_bytes()).hexdigest()
    d = arrays["s_t"].shape[1]
    identity = {
        "format": dp.EXPORT_FORMAT, "overrides": [], "npz_sha256": sha,
        "env": {"name": "cartpole", "state_dim": d, "n_actions": n_actions},
        "params": {}, "tags": {}, "transitions": len(arrays["a_t"]),
    }  # fmt: skip
    (folder / "dataset.json").write_text(json.dumps(identity))
    return folder


def synthetic() -> dict[str, np.ndarray]:
    """Four episodes of ours, built to exercise every case: one that terminates; one truncated by
    a time limit (not terminal) whose successor starts elsewhere; one flagged in
    ``episode_start`` although its first state continues the previous next state (a user's
    file), which terminates; one whose states jump inside it (not flagged) and which the data's
    end cuts off (not terminal)."""
    rng = np.random.default_rng(0)
    lengths, terminal_end = [3, 4, 2, 5], [True, False, True, False]
    s_t, s_tp1, term, start = [], [], [], []
    prev = None
    for k, (T, ends) in enumerate(zip(lengths, terminal_end, strict=True)):
        s = rng.normal(size=(T + 1, 4))
        if k == 2:
            s[0] = prev  # continues the previous next state, yet flagged as a new episode
        if k == 3:
            s[3] += 10.0  # a jump between rows 2 and 3: s_t[3] != s_tp1[2]
            nxt = s[1:].copy()
            nxt[2] = rng.normal(size=4)
        else:
            nxt = s[1:]
        s_t.append(s[:-1])
        s_tp1.append(nxt)
        term.append(np.array([False] * (T - 1) + [ends]))
        start.append(np.array([True] + [False] * (T - 1)))
        prev = s[-1]
    n = sum(lengths)
    return {
        "s_t": np.concatenate(s_t), "s_tp1": np.concatenate(s_tp1),
        "a_t": rng.integers(0, 2, size=n), "r_t": rng.normal(size=n),
        "terminal_t": np.concatenate(term), "episode_start": np.concatenate(start),
    }  # fmt: skip


def d3rlpy_transitions(dataset) -> list:
    """Every transition of an ``MDPDataset`` in order (episode by episode), as the default
    transition picker gives it to the algorithms."""
    pick = BasicTransitionPicker()
    return [pick(ep, k) for ep in dataset.episodes for k in range(ep.transition_count)]


def assert_same_transitions(dataset, arrays: dict[str, np.ndarray]) -> None:
    """d3rlpy's transitions are ours row for row: state, action, reward, next state (zeros
    after a terminal one: its target is r), terminal flag."""
    got = d3rlpy_transitions(dataset)
    assert len(got) == len(arrays["a_t"]) == dataset.transition_count
    f32 = np.float32
    for t, tr in enumerate(got):
        assert np.array_equal(tr.observation, arrays["s_t"][t].astype(f32)), t
        assert int(tr.action[0]) == int(arrays["a_t"][t]), t
        assert tr.reward[0] == f32(arrays["r_t"][t]), t
        assert tr.terminal == float(arrays["terminal_t"][t]), t
        expected_next = (
            np.zeros(arrays["s_t"].shape[1], f32)
            if arrays["terminal_t"][t]
            else arrays["s_tp1"][t].astype(f32)
        )
        assert np.array_equal(tr.next_observation, expected_next), t


def test_every_transition_survives_the_conversion():
    arrays = synthetic()
    dataset = dp.to_mdp_dataset(arrays, n_actions=2)
    assert_same_transitions(dataset, arrays)
    counts = dp.conversion_counts(arrays)
    # ours: 4 episodes; d3rlpy's: +1 where the states jump inside the last one
    assert counts["episodes"] == 4 and counts["d3rlpy_episodes"] == 5 == len(dataset.episodes)
    assert counts["extra_splits"] == 1
    # terminated: episodes 0 and 2; timed out (an extra row each): 1, and both parts of 3
    assert counts["terminated_episodes"] == 2 and counts["timeout_episodes"] == 3
    assert counts["rows"] == 14 + 3
    assert [ep.terminated for ep in dataset.episodes] == [True, False, True, False, False]
    # a timed-out episode keeps its last transition through the extra row (T + 1 observations)
    assert [ep.size() for ep in dataset.episodes] == [3, 5, 2, 4, 3]


def test_d3rlpy_drops_a_timed_out_episode_s_last_transition_without_the_extra_row():
    """The fact the extra row is for: d3rlpy 2.8.1 takes next observations from the next row,
    so an episode flagged `timeouts` has one transition fewer than rows."""
    obs = np.arange(8, dtype=np.float32).reshape(4, 2)
    ds = d3rlpy.dataset.MDPDataset(
        obs, np.zeros(4, dtype=np.int64), np.ones(4, dtype=np.float32),
        terminals=np.zeros(4, np.float32), timeouts=np.array([0, 0, 0, 1], np.float32),
        action_space=d3rlpy.ActionSpace.DISCRETE, action_size=2,
    )  # fmt: skip
    assert ds.transition_count == 3
    terminal = d3rlpy.dataset.MDPDataset(
        obs, np.zeros(4, dtype=np.int64), np.ones(4, dtype=np.float32),
        terminals=np.array([0, 0, 0, 1], np.float32),
        action_space=d3rlpy.ActionSpace.DISCRETE, action_size=2,
    )  # fmt: skip
    assert terminal.transition_count == 4
    last = BasicTransitionPicker()(terminal.episodes[0], 3)
    assert last.terminal == 1.0 and not last.next_observation.any()


@pytest.mark.skipif(not QMAX_PYTHON.is_file(), reason=f"no project environment {QMAX_PYTHON}")
def test_a_real_export_converts_episode_for_episode(tmp_path):
    """``python src/peers.py export`` of a real config (collected cart-pole data, in the project's
    environment): d3rlpy's episodes are ours, each with our states, actions, rewards and
    terminal flag; every transition is ours."""
    out = tmp_path / "export"
    subprocess.run(
        [str(QMAX_PYTHON), str(ROOT / "src" / "peers.py"), "export", "experiment=smoke",
         f"dataset.cache_dir={tmp_path / 'cache'}", "--out", str(out)],
        check=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
    )  # fmt: skip
    arrays, identity = dp.read_export(out)
    dataset = dp.to_mdp_dataset(arrays, int(identity["env"]["n_actions"]))
    starts = np.flatnonzero(arrays["episode_start"])
    ends = np.append(starts[1:], len(arrays["a_t"]))
    assert len(dataset.episodes) == len(starts) == identity["episodes"]
    for ep, i, j in zip(dataset.episodes, starts, ends, strict=True):
        T = j - i
        assert np.array_equal(ep.observations[:T], arrays["s_t"][i:j].astype(np.float32))
        assert np.array_equal(ep.actions[:T, 0], arrays["a_t"][i:j])
        assert np.array_equal(ep.rewards[:T, 0], arrays["r_t"][i:j].astype(np.float32))
        assert ep.terminated == bool(arrays["terminal_t"][j - 1])
        assert not arrays["terminal_t"][i : j - 1].any()
        if not ep.terminated:  # the data's end: the last next state as the extra row
            assert np.array_equal(ep.observations[T], arrays["s_tp1"][j - 1].astype(np.float32))
    assert_same_transitions(dataset, arrays)


def test_training_saves_a_greedy_policy_per_checkpoint(tmp_path):
    export = write_export(tmp_path / "export", synthetic())
    folder = dp.train(
        export,
        "dqn",
        3,
        n_steps=20,
        checkpoint_every=10,
        params={"batch_size": 4},
        log=lambda s: None,
    )
    assert folder == export / "policies" / "dqn_seed3"
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["finished"] and manifest["mode"] == "d3rlpy-dqn" and manifest["seed"] == 3
    assert [c["step"] for c in manifest["checkpoints"]] == [10, 20]
    assert manifest["params"] == {"batch_size": 4}
    assert manifest["config"]["batch_size"] == 4  # d3rlpy's full config
    assert manifest["config"]["target_update_interval"] == 8000  # its default
    assert manifest["conversion"]["transitions"] == 14
    import torch

    policy = torch.jit.load(str(folder / manifest["checkpoints"][-1]["file"]))
    out = policy(torch.zeros((5, 4)))
    assert out.shape == (5,) and out.dtype == torch.int64


def test_a_variant_has_its_own_folder_and_mode(tmp_path):
    export = write_export(tmp_path / "export", synthetic())
    params = {"batch_size": 4, "target_update_interval": 5}
    folder = dp.train(export, "dqn", 1, n_steps=10, checkpoint_every=10, params=params,
                      variant="small_lr", log=lambda s: None)  # fmt: skip
    assert folder == export / "policies" / "dqn-small_lr_seed1"
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["mode"] == "d3rlpy-dqn-small_lr" and manifest["variant"] == "small_lr"
    assert manifest["config"]["target_update_interval"] == 5
    assert not (export / "policies" / "dqn_seed1").exists()  # the default's folder untouched
    with pytest.raises(dp.PeerDataError, match="--variant 'Small LR'"):
        dp.train(export, "dqn", 1, n_steps=10, checkpoint_every=10, variant="Small LR")
    assert not (export / "policies" / "dqn-Small LR_seed1").exists()  # refused before any work


@pytest.mark.parametrize("algorithm", sorted(dp.ALGORITHMS))
def test_save_policy_is_the_greedy_predict(tmp_path, algorithm):
    """``save_policy`` (TorchScript) maps float32 states (B, d) to the actions of d3rlpy's own
    greedy ``predict``, for every algorithm the peers offer."""
    import torch

    arrays = synthetic()
    d3rlpy.seed(0)
    config = dp.algorithm_config(algorithm, {"batch_size": 4})
    algo = config.create(device=False)
    algo.fit(dp.to_mdp_dataset(arrays, 2), n_steps=5, n_steps_per_epoch=5, show_progress=False,
             logger_adapter=d3rlpy.logging.NoopAdapterFactory())  # fmt: skip
    algo.save_policy(str(tmp_path / "p.pt"))
    states = np.random.default_rng(1).normal(size=(64, 4)).astype(np.float32)
    got = torch.jit.load(str(tmp_path / "p.pt"))(torch.from_numpy(states))
    assert got.dtype == torch.int64 and got.shape == (64,)
    assert np.array_equal(got.numpy(), algo.predict(states))


def test_a_bad_export_is_a_clear_error(tmp_path):
    with pytest.raises(dp.PeerDataError, match="missing; export a dataset first"):
        dp.read_export(tmp_path)
    export = write_export(tmp_path / "e", synthetic())
    with np.load(export / "transitions.npz") as f:
        arrays = dict(f)
    np.savez(export / "transitions.npz", **{**arrays, "r_t": arrays["r_t"] + 1})
    with pytest.raises(dp.PeerDataError, match="SHA-256"):
        dp.read_export(export)
    with pytest.raises(dp.PeerDataError, match="multiple of --checkpoint-every"):
        dp.train(
            write_export(tmp_path / "f", synthetic()), "dqn", 0, n_steps=25, checkpoint_every=10
        )
    with pytest.raises(dp.PeerDataError, match="unknown algorithm"):
        dp.algorithm_config("ppo", {})


@pytest.mark.parametrize("algorithm", sorted(dp.CONTINUOUS_ALGORITHMS))
def test_a_continuous_export_trains_the_continuous_algorithms(tmp_path, algorithm):
    """An export of a continuous action (its candidates in ``env.action_values``, ``a_t`` their
    index): the MDPDataset holds the box actions ``values[a_t]``, a continuous algorithm trains
    on it and its saved policy emits box actions (B, 1) inside the box; a discrete algorithm on
    it, or a continuous one on a discrete export, is a clear error."""
    arrays = synthetic()
    values = np.linspace(-2.0, 2.0, 21).astype(np.float32).astype(np.float64)
    arrays["a_t"] = np.arange(len(arrays["a_t"])) % 21
    export = write_export(tmp_path / "export", arrays, n_actions=21)
    identity = json.loads((export / "dataset.json").read_text())
    identity["env"]["action_values"] = values.tolist()
    (export / "dataset.json").write_text(json.dumps(identity))
    dataset = dp.to_mdp_dataset(arrays, 21, dp.action_values(identity))
    first = dataset.episodes[0]
    assert first.actions.dtype == np.float32 and first.actions.shape[1] == 1
    assert np.array_equal(first.actions[:3, 0], values[arrays["a_t"][:3]].astype(np.float32))
    folder = dp.train(export, algorithm, 0, n_steps=10, checkpoint_every=10,
                      params={"batch_size": 4}, log=lambda s: None)  # fmt: skip
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["mode"] == dp.CONTINUOUS_ALGORITHMS[algorithm][1]
    assert manifest["config"]["action_scaler"]["type"] == "min_max"
    import torch

    policy = torch.jit.load(str(folder / manifest["checkpoints"][-1]["file"]))
    out = policy(torch.randn((50, 4)) * 3)
    assert out.shape == (50, 1) and out.dtype == torch.float32
    assert float(out.min()) >= -2.0 - 1e-5 and float(out.max()) <= 2.0 + 1e-5
    with pytest.raises(dp.PeerDataError, match="does not train on a continuous action's export"):
        dp.train(export, "dqn", 0, n_steps=10, checkpoint_every=10, log=lambda s: None)
    discrete = write_export(tmp_path / "discrete", synthetic())
    with pytest.raises(dp.PeerDataError, match="does not train on a discrete export"):
        dp.train(discrete, algorithm, 0, n_steps=10, checkpoint_every=10, log=lambda s: None)


def constant_policy_folder(export: Path, action: int, name: str) -> Path:
    """A finished policy folder whose two checkpoints both always take ``action`` (traced
    TorchScript, states (B, d) float32 -> actions (B,) int64, as ``save_policy`` writes)."""
    import torch

    folder = export / "policies" / name
    folder.mkdir(parents=True)
    identity = json.loads((export / "dataset.json").read_text())

    def act(x: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0],), action, dtype=torch.int64) + 0 * x[:, 0].long()

    checkpoints = []
    for step in (10, 20):
        file = dp.POLICY_FILE.format(step)
        torch.jit.trace(act, torch.zeros(1, 4)).save(str(folder / file))
        checkpoints.append({"step": step, "file": file, "train_seconds": 0.0})
    manifest = {"format": dp.MANIFEST_FORMAT, "mode": f"d3rlpy-{name}", "seed": 0,
                "dataset": identity, "checkpoints": checkpoints, "finished": True}  # fmt: skip
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def one_step_bandit(n: int = 2000) -> dict[str, np.ndarray]:
    """Episodes of one transition each (every one terminal: FQE's target is the reward), reward
    1 for action 1 and 0 for action 0: a policy's value is exactly its action."""
    rng = np.random.default_rng(0)
    a = rng.integers(0, 2, size=n)
    s = rng.normal(size=(n, 4))
    return {
        "s_t": s, "s_tp1": rng.normal(size=(n, 4)), "a_t": a, "r_t": a.astype(np.float64),
        "terminal_t": np.ones(n, dtype=bool), "episode_start": np.ones(n, dtype=bool),
    }  # fmt: skip


def test_fqe_estimates_each_checkpoint_s_value(tmp_path):
    """``fqe``: d3rlpy's DiscreteFQE (FQEConfig's defaults) per checkpoint, its estimate the mean
    Q_FQE(s_0, pi(s_0)) over the episode starts: on a one-step problem whose values are known
    (1 for the policy of action 1, 0 for action 0) it estimates them; the file keeps the settings
    and an estimate already made with them is not made again; other settings estimate again."""
    export = write_export(tmp_path / "export", one_step_bandit())
    ones = constant_policy_folder(export, 1, "ones_seed0")
    zeros = constant_policy_folder(export, 0, "zeros_seed0")
    est = {}
    for folder in (ones, zeros):
        out = dp.fqe(folder, n_steps=1500, log=lambda s: None)
        found = json.loads(out.read_text())
        assert found["settings"]["n_steps"] == 1500 and found["settings"]["config"]["gamma"] == 0.99
        assert [c["step"] for c in found["checkpoints"]] == [10, 20]
        est[folder.name] = [c["estimate"] for c in found["checkpoints"]]
    assert all(abs(v - 1.0) < 0.15 for v in est["ones_seed0"]), est
    assert all(abs(v) < 0.15 for v in est["zeros_seed0"]), est
    before = (ones / dp.FQE_FILE).read_text()
    dp.fqe(ones, n_steps=1500, log=lambda s: pytest.fail(f"estimated again: {s}"))
    assert (ones / dp.FQE_FILE).read_text() == before  # kept: the same settings
    lines = []
    dp.fqe(ones, n_steps=20, log=lines.append)
    assert len(lines) == 2  # other settings: both checkpoints estimated again
    assert json.loads((ones / dp.FQE_FILE).read_text())["settings"]["n_steps"] == 20


def test_fqe_refuses_what_it_cannot_estimate(tmp_path):
    export = write_export(tmp_path / "export", one_step_bandit(50))
    folder = constant_policy_folder(export, 1, "ones_seed0")
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").write_text(json.dumps({**manifest, "finished": False}))
    with pytest.raises(dp.PeerDataError, match="has not finished"):
        dp.fqe(folder, n_steps=5)
    with pytest.raises(dp.PeerDataError, match="no manifest.json"):
        dp.fqe(tmp_path, n_steps=5)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    identity = json.loads((export / "dataset.json").read_text())
    identity["env"]["action_values"] = [-1.0, 1.0]
    (export / "dataset.json").write_text(json.dumps(identity))
    (folder / "manifest.json").write_text(json.dumps({**manifest, "dataset": identity}))
    with pytest.raises(dp.PeerDataError, match="continuous action's peer"):
        dp.fqe(folder, n_steps=5)
    assert not (folder / dp.FQE_FILE).exists()  # refused before any work


def test_fqe_through_both_environments(tmp_path):
    """``python src/peers.py fqe`` (the project's environment) on a real export's scored policy
    folder: it runs ``fqe`` here in .venv-peers, then logs each checkpoint's estimate into the
    folder's scored run in the MLflow store, at the checkpoints' steps."""
    out, store = tmp_path / "export", tmp_path / "store"
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    where = [f"dataset.cache_dir={tmp_path / 'cache'}", f"tracking.uri=sqlite:///{store}/mlflow.db"]
    qmax = [str(QMAX_PYTHON), str(ROOT / "src" / "peers.py")]
    run = dict(check=True, cwd=ROOT, env=env, capture_output=True, text=True)
    store.mkdir()
    subprocess.run([*qmax, "export", "experiment=smoke", *where, "--out", str(out)], **run)
    folder = dp.train(out, "dqn", 0, n_steps=20, checkpoint_every=10, params={"batch_size": 8},
                      log=lambda s: None)  # fmt: skip
    evaluation = ["eval.episodes=5", "eval.steps=50"]
    subprocess.run([*qmax, "score", str(folder), *where, *evaluation], **run)
    done = subprocess.run(
        [*qmax, "fqe", str(folder), *where, *evaluation, "--n-steps", "30"], **run
    )
    assert "FQE estimates of 2 checkpoints logged" in done.stdout, done.stdout + done.stderr
    found = json.loads((folder / dp.FQE_FILE).read_text())
    assert found["settings"]["n_steps"] == 30
    read = (
        "import json, sys; from mlflow.tracking import MlflowClient; "
        f"c = MlflowClient('sqlite:///{store}/mlflow.db'); "
        "runs = [r for e in c.search_experiments() for r in c.search_runs([e.experiment_id]) "
        "if r.data.tags.get('mode') == 'd3rlpy-dqn']; "
        "print(json.dumps({m.step: m.value for m in "
        "c.get_metric_history(runs[0].info.run_id, 'fqe_estimate')}))"
    )
    logged = json.loads(subprocess.run([str(QMAX_PYTHON), "-c", read], **run).stdout)
    want = {str(c["step"]): c["estimate"] for c in found["checkpoints"]}
    assert logged == pytest.approx(want) and sorted(logged) == ["10", "20"]
