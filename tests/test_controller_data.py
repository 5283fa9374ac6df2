"""Data from a controller (qmax.data.behaviour, dataset=controller) and the data regimes
(dataset=random|medium|expert|mixed): real Gymnasium collection, seeded and bit-identical; epsilon
1 is the paper's random data and epsilon 0 the controller's own actions; explicit episodes and
terminals; the checked cache and the run identity; bad controller files refused before any run
or cache; a controller exported by qmax.interop.export as a source; the default run key unchanged."""

from __future__ import annotations

import logging
import math
import re

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from conftest import compose_config, typed_config
from qmax import data
from qmax.data import behaviour, transitions, user_data
from qmax.envs import acrobot, cartpole
from qmax.experiment import config, identity, runner
from qmax.interop import export
from qmax.method.networks import QNetwork
from small_runs import small_run

REGIMES = ("random", "medium", "expert", "mixed")


def arrays(d: data.Transitions) -> dict[str, np.ndarray]:
    return {k: getattr(d, k).numpy() for k in behaviour._FIELDS if getattr(d, k) is not None}


def assert_identical(a: data.Transitions, b: data.Transitions, fields=transitions._FIELDS) -> None:
    for f in fields:
        assert torch.equal(getattr(a, f), getattr(b, f)), f


def balance() -> behaviour.BehaviourController:
    return behaviour.load("builtin:balance", cartpole.ENV)


def run_key(*overrides: str, ctrl=None) -> str:
    digest = behaviour.digest(ctrl) if ctrl is not None else ""
    return identity.run_key(config.as_plain(compose_config(*overrides)), digest, version="v")


# -- the default run and the paper's data do not move ------------------------------------------
# Run keys (config part, code version "v") as computed before the controller source existed.
PINNED_KEYS = {
    (): "c131a14b0ccbe780",
    ("experiment=smoke",): "f7ebf23ab39dffa8",
    ("env=acrobot",): "5d95fe4b18a86fa9",
    ("dataset.size=5000",): "6b9806284b227c0b",
    ("dataset=file", "dataset.path=x.npz"): "bd3f455c28cac1f8",
}


@pytest.mark.parametrize("overrides", list(PINNED_KEYS), ids=lambda o: ",".join(o) or "default")
def test_existing_run_keys_are_unchanged(overrides):
    assert run_key(*overrides) == PINNED_KEYS[overrides]
    flat = config.params(config.as_plain(compose_config(*overrides)))
    assert not set(config.ADDED_KEYS) & set(flat)  # the new keys are not even logged


def test_the_random_regime_is_the_papers_config_and_run():
    for env in ("cartpole", "acrobot"):
        assert config.as_plain(compose_config(f"env={env}", "dataset=random")) == (
            config.as_plain(compose_config(f"env={env}"))
        )
    assert run_key("dataset=random") == PINNED_KEYS[()]


@pytest.mark.parametrize("env", ["cartpole", "acrobot", "mountaincar"])
def test_every_regime_composes_for_every_env(env):
    seen = set()
    for regime in REGIMES:
        c = typed_config(f"env={env}", f"dataset={regime}", "dataset.size=5000")
        assert c.dataset.size == 5000  # the sweep's other overrides reach every regime
        seen.add((c.dataset.name, c.dataset.controller, c.dataset.epsilon, c.dataset.random_part))
    assert len(seen) == 4
    expert = typed_config(f"env={env}", "dataset=expert").dataset
    mixed = typed_config(f"env={env}", "dataset=mixed").dataset
    assert (mixed.controller, mixed.epsilon, mixed.random_part) == (
        expert.controller, expert.epsilon, 0.5,
    )  # fmt: skip
    keys = {run_key(f"env={env}", f"dataset={r}") for r in REGIMES}
    assert len(keys) == 4


@pytest.mark.parametrize("size", [2000, 5000, 20000])
def test_random_data_of_the_study_sizes(size, tmp_path):
    c = typed_config(f"dataset.size={size}")
    d = data.load_or_collect(cartpole.ENV, tmp_path, c.dataset.size, c.dataset.seed)
    assert len(d) == size
    paper = data.collect(cartpole.ENV, 2000, 0)  # every size starts with the same episodes
    assert_identical(d.subset(torch.arange(2000)), paper)


@pytest.mark.slow
def test_random_data_of_100k_transitions(tmp_path):
    d = data.load_or_collect(cartpole.ENV, tmp_path, 100_000, 0)
    assert len(d) == 100_000 and int(d.terminal_t.sum()) > 4000


# -- collection ---------------------------------------------------------------------------------
def test_same_seed_gives_identical_arrays_and_another_seed_other_ones():
    ctrl = balance()
    a = behaviour.collect(cartpole.ENV, ctrl, 600, 0, 0.3, 0.0)
    b = behaviour.collect(cartpole.ENV, balance(), 600, 0, 0.3, 0.0)
    for k, v in arrays(a).items():
        assert v.tobytes() == arrays(b)[k].tobytes(), k
    c = behaviour.collect(cartpole.ENV, ctrl, 600, 1, 0.3, 0.0)
    assert not torch.equal(a.s_t, c.s_t) and not torch.equal(a.a_t, c.a_t)


def test_epsilon_one_is_exactly_the_random_policy_data():
    for env, spec in ((cartpole.ENV, "builtin:balance"), (acrobot.ENV, "builtin:swing_up")):
        ctrl = behaviour.load(spec, env)
        mine = behaviour.collect(env, ctrl, 400, 3, 1.0, 0.0)
        assert_identical(mine, data.collect(env, 400, 3))


def test_epsilon_zero_gives_the_controllers_actions_on_the_logged_states():
    d = behaviour.collect(cartpole.ENV, balance(), 1200, 0, 0.0, 0.0)
    obs = d.s_t.numpy().astype(np.float32)  # CartPole-v1's observation is the float32 state
    assert np.array_equal(d.a_t.numpy(), behaviour.BALANCE_GAINS @ obs.T.astype(np.float64) > 0)
    # with epsilon, about epsilon / 2 of the actions differ (a random action may agree)
    e = behaviour.collect(cartpole.ENV, balance(), 4000, 0, 0.4, 0.0)
    own = behaviour._balance(e.s_t.numpy().astype(np.float32))
    assert abs(float((own != e.a_t.numpy()).mean()) - 0.2) < 0.03


def test_episodes_and_terminals_are_explicit_and_recoverable():
    limit = 500  # CartPole-v1's time limit
    expert = behaviour.collect(cartpole.ENV, balance(), 1200, 0, 0.05, 0.0)
    assert expert.episode_start.nonzero().flatten().tolist() == [0, 500, 1000]
    assert not expert.terminal_t.any()  # the expert is cut by the time limit only
    st = behaviour.statistics(expert, cartpole.ENV)
    assert st["episodes"] == 2 and st["mean_episode_length"] == limit
    mixed = behaviour.collect(cartpole.ENV, balance(), 1000, 0, 0.05, 0.5)
    random_half = data.collect(cartpole.ENV, 500, 0)
    assert_identical(mixed.subset(torch.arange(500)), random_half)  # the paper's first episodes
    assert bool(mixed.episode_start[500])  # the switch is a reset
    for d in (expert, mixed, behaviour.collect(cartpole.ENV, balance(), 3000, 0, 0.5, 0.0)):
        start = d.episode_start
        # within an episode the states chain; a terminal transition ends its episode
        chained = (d.s_t[1:] == d.s_tp1[:-1]).all(dim=1)
        assert torch.equal(chained, ~start[1:])
        assert not (d.terminal_t[:-1] & ~start[1:]).any()
        assert torch.equal(d.terminal_t, cartpole.terminal(d.s_tp1))
        inferred = data.Transitions(d.s_t, d.a_t, d.r_t, d.s_tp1, d.terminal_t)
        assert torch.equal(data.episode_starts(inferred), start)  # inference agrees
        lengths = [j - i for i, j in behaviour.episodes(d)]
        assert max(lengths) <= limit and sum(lengths) == len(d)


def test_the_builtin_balance_keeps_the_pole_up_for_5000_steps():
    s = cartpole.ENV.reset_states(200, torch.Generator().manual_seed(0))  # (200, 4)
    alive = torch.ones(200, dtype=torch.bool)
    for _ in range(5000):
        a = torch.from_numpy(behaviour._balance(s.numpy().astype(np.float32)))
        s = cartpole.step(s, a)
        alive &= ~cartpole.terminal(s)
    assert bool(alive.all())


# -- cache and run identity ---------------------------------------------------------------------
def test_cache_hit_gives_identical_data_and_every_input_changes_the_key(tmp_path, caplog):
    ctrl = balance()
    args = (cartpole.ENV, ctrl, tmp_path, 800, 0, 0.2, 0.0)
    first = behaviour.load_or_collect(*args)
    files = sorted(p.name for p in tmp_path.iterdir())
    with caplog.at_level(logging.INFO, logger="qmax.data.behaviour"):
        again = behaviour.load_or_collect(*args)
    assert any("using cache" in r.getMessage() for r in caplog.records)
    assert_identical(first, again, behaviour._FIELDS)
    assert sorted(p.name for p in tmp_path.iterdir()) == files  # nothing new written
    meta = behaviour.cache_metadata(cartpole.ENV, ctrl, 800, 0, 0.2, 0.0)
    paths = {behaviour.cache_paths(tmp_path, meta, cartpole.ENV)}
    for change in ({"epsilon": 0.3}, {"size": 900}, {"seed": 1}, {"random_part": 0.5}):
        kw = {"size": 800, "seed": 0, "epsilon": 0.2, "random_part": 0.0, **change}
        other = behaviour.cache_metadata(cartpole.ENV, ctrl, **kw)
        assert other != meta
        paths.add(behaviour.cache_paths(tmp_path, other, cartpole.ENV))
    assert len(paths) == 5
    assert meta["gymnasium_version"] and meta["controller"] == "builtin:balance"


def test_run_key_follows_controller_file_epsilon_size_and_seed(tmp_path):
    path = tmp_path / "c.pt"
    base = ("dataset=controller", f"dataset.controller={path}")
    save_controller(path, seed=0)
    a = behaviour.load(str(path), cartpole.ENV)
    key = run_key(*base, ctrl=a)
    save_controller(path, seed=1)  # new contents, same path
    b = behaviour.load(str(path), cartpole.ENV)
    assert a.ident != b.ident and run_key(*base, ctrl=b) != key
    meta_a = behaviour.cache_metadata(cartpole.ENV, a, 100, 0, 0.0, 0.0)
    meta_b = behaviour.cache_metadata(cartpole.ENV, b, 100, 0, 0.0, 0.0)
    assert behaviour.cache_paths(tmp_path, meta_a, cartpole.ENV) != (
        behaviour.cache_paths(tmp_path, meta_b, cartpole.ENV)
    )
    others = {
        run_key(*base, "dataset.epsilon=0.1", ctrl=a), run_key(*base, "dataset.size=5000", ctrl=a),
        run_key(*base, "dataset.seed=1", ctrl=a), run_key(*base, "dataset.random_part=0.5", ctrl=a),
        run_key("dataset=controller", "dataset.controller=builtin:balance", ctrl=balance()),
    }  # fmt: skip
    assert len(others | {key}) == 6


# -- controllers from files ---------------------------------------------------------------------
def save_controller(path, seed: int = 0, env=cartpole.ENV) -> torch.jit.ScriptModule:
    """A controller as src/export.py writes it, from a freshly initialised Q-network."""
    net = QNetwork(
        (16,), "relu", torch.Generator().manual_seed(seed), state_dim=env.state_dim,
        n_actions=env.n_actions,
    )  # fmt: skip
    info = export.ControllerInfo(
        env=env.name, observation=env.observation, state_dim=env.state_dim,
        n_actions=env.n_actions, action_names=env.action_names, activation="relu",
    )  # fmt: skip
    module = export.script(export.Controller(net.state_dict(), info))
    export.save(module, path, export.metadata(info))
    return module


def test_an_exported_controller_is_a_source(tmp_path):
    for env in (cartpole.ENV, acrobot.ENV):
        path = tmp_path / f"{env.name}.pt"
        module = save_controller(path, env=env)
        ctrl = behaviour.load(str(path), env)
        assert ctrl.ident == behaviour.cache.sha256(path)
        d = behaviour.collect(env, ctrl, 300, 0, 0.0, 0.0)
        gym_env = __import__("gymnasium").make(env.gym_id)
        obs = [gym_env.reset(seed=0)[0]]
        for t in range(len(d) - 1):  # the observations the controller saw, replayed
            o, _, term, trunc, _ = gym_env.step(int(d.a_t[t]))
            obs.append(gym_env.reset()[0] if term or trunc else o)
        expected = module(torch.from_numpy(np.stack(obs)))
        assert torch.equal(d.a_t, expected)


class _Wrong(torch.nn.Module):
    def __init__(self, kind: str):
        super().__init__()
        self.kind = kind

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.kind == "six_inputs":
            return torch.argmax(obs @ torch.ones(6, 2), dim=1)
        if self.kind == "two_outputs":
            return torch.zeros(obs.shape[0], 2, dtype=torch.int64)
        if self.kind == "floats":
            return torch.zeros(obs.shape[0])
        return torch.full((obs.shape[0],), 2, dtype=torch.int64)  # out of range for cart-pole


BAD = [
    ("missing", "no such file"),
    ("garbage", "not a TorchScript file"),
    ("acrobot", "exported from a run on env acrobot"),
    (
        "six_inputs",
        re.escape("on a reset observation (a batch of shape (1, 4) float32) failed: ")
        + "RuntimeError: mat1 and mat2 shapes cannot be multiplied",
    ),
    ("two_outputs", r"returned shape \(1, 2\), expected \(1,\)"),
    ("floats", "returned dtype float32, expected integer actions"),
    ("out_of_range", r"returned action 2, outside \[0, 2\) \(env cartpole's actions"),
]


def bad_file(tmp_path, kind: str):
    path = tmp_path / f"{kind}.pt"
    if kind == "garbage":
        path.write_bytes(b"not a model")
    elif kind == "acrobot":
        save_controller(path, env=acrobot.ENV)
    elif kind != "missing":
        torch.jit.save(torch.jit.script(_Wrong(kind)), str(path))
    return path


@pytest.mark.parametrize(("kind", "message"), BAD, ids=[k for k, _ in BAD])
def test_a_bad_controller_is_refused_naming_the_problem(tmp_path, kind, message):
    path = bad_file(tmp_path, kind)
    with pytest.raises(user_data.DatasetError, match=message) as err:
        behaviour.load(str(path), cartpole.ENV)
    assert f"dataset.controller={str(path)!r}" in str(err.value)


def test_an_unknown_builtin_is_refused_naming_the_known_ones():
    with pytest.raises(behaviour.ControllerDataError, match="known: builtin:balance"):
        behaviour.load("builtin:swing_up", cartpole.ENV)


def test_a_bad_controller_stops_the_run_before_any_store_or_cache(tmp_path):
    path = bad_file(tmp_path, "out_of_range")
    db, cache_dir = tmp_path / "mlflow.db", tmp_path / "cache"
    cfg = compose_config(
        "experiment=smoke", "dataset=controller", f"dataset.controller={path}",
        f"tracking.uri=sqlite:///{db}", f"dataset.cache_dir={cache_dir}",
    )  # fmt: skip
    with pytest.raises(user_data.DatasetError, match="outside"):
        runner.run(cfg)
    assert not db.exists() and not cache_dir.exists()


def test_an_action_out_of_range_during_collection_writes_no_cache(tmp_path):
    calls = []

    def late(obs):  # right on the reset observation, wrong later
        calls.append(1)
        return np.full(obs.shape[0], 0 if len(calls) < 50 else 7, dtype=np.int64)

    ctrl = behaviour.BehaviourController("late.pt", "x" * 64, late)
    with pytest.raises(behaviour.ControllerDataError, match="step 49.*action 7"):
        behaviour.load_or_collect(cartpole.ENV, ctrl, tmp_path, 500, 0, 0.0, 0.0)
    assert list(tmp_path.iterdir()) == []


def test_config_checks_of_the_controller_source():
    for overrides, message in [
        (("dataset=controller",), "dataset.controller is missing"),
        (("dataset=expert", "dataset.epsilon=1.5"), r"dataset.epsilon=1.5 is invalid"),
        (("dataset=mixed", "dataset.random_part=1"), r"dataset.random_part=1.0 is invalid"),
        (("dataset.controller=builtin:balance",), "invalid with dataset=random_policy"),
        (("dataset.epsilon=0.1",), "only dataset=controller runs a controller"),
    ]:
        with pytest.raises(config.ConfigError, match=message):
            typed_config(*overrides)


# -- a real run ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_run_on_expert_data_logs_the_behaviour(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    run_id = small_run(uri, tmp_path, "dataset=expert", "dataset.size=1200")
    run = MlflowClient(uri).get_run(run_id)
    assert run.info.status == "FINISHED"
    tags, params = run.data.tags, run.data.params
    assert params["dataset.name"] == "controller" and params["dataset.epsilon"] == "0.05"
    assert tags["dataset_controller"] == "builtin:balance" and tags["dataset_epsilon"] == "0.05"
    assert tags["dataset_episodes"] == "2" and tags["dataset_mean_episode_length"] == "500"
    assert tags["dataset_min_episode_length"] == tags["dataset_max_episode_length"] == "500"
    assert math.isfinite(float(tags["dataset_mean_return"]))
    assert "dataset_sha256" not in tags
    assert len(list((tmp_path / "cache").glob("cartpole_builtin-balance_eps0.05_n1200*"))) == 2
    # the same config again is the same run (skipped)
    assert small_run(uri, tmp_path, "dataset=expert", "dataset.size=1200") == run_id
    # the default source logs its behaviour too
    rid = small_run(uri, tmp_path)
    t = MlflowClient(uri).get_run(rid).data.tags
    assert t["dataset_controller"] == "random" and int(t["dataset_episodes"]) > 30
