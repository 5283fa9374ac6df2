"""Lunar lander (env=lunarlander, Gymnasium LunarLander-v3): a problem known only through
Gymnasium. Its data are Gymnasium's own (observations as states, its rewards), its built-in
controller is Gymnasium's heuristic lander, its evaluation runs Gymnasium itself and counts the
episodes whose return reaches 200, and a run needs the learned model with a learned reward and
termination: real Box2D environments throughout (the box2d extra)."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.box2d.lunar_lander import heuristic
from mlflow.tracking import MlflowClient

from conftest import compose_config
from qmax import data, envs
from qmax.data import behaviour, transitions
from qmax.envs import lunarlander
from qmax.experiment import config
from qmax.method import backends, evaluate
from qmax.method.networks import QNetwork
from small_runs import small_run

ENV = lunarlander.ENV


def test_it_is_an_observed_environment_without_equations():
    assert envs.get("lunarlander") is ENV and "lunarlander" in envs.NAMES
    assert ENV.observed and not ENV.equations and ENV.success == "return"
    assert ENV.success_return == gymnasium.spec(ENV.gym_id).reward_threshold == 200
    assert ENV.state_dim == gymnasium.make(ENV.gym_id).observation_space.shape[0] == 8
    assert ENV.n_actions == gymnasium.make(ENV.gym_id).action_space.n == 4
    with pytest.raises(envs.NoEquationsError, match="env=lunarlander has no transition equations"):
        ENV.step(torch.zeros(1, 8), torch.zeros(1, dtype=torch.int64))


def test_the_builtin_heuristic_is_gymnasiums_action_for_action():
    g = gymnasium.make(ENV.gym_id)
    ctrl = behaviour.load("builtin:heuristic", ENV)
    seen = set()
    for seed in range(3):
        obs, _ = g.reset(seed=seed)
        for _ in range(1000):
            a = heuristic(g, obs)
            assert int(ctrl.act(obs[None])[0]) == a
            seen.add(a)
            obs, _, terminated, truncated, _ = g.step(a)
            if terminated or truncated:
                break
    assert seen == {0, 1, 2, 3}  # every branch of the rule was taken


def replay(d: data.Transitions, seed: int):
    """Gymnasium's own observations, rewards and flags for the logged actions, episode by
    episode (the first reset seeded with ``seed``, as the collection)."""
    g = gymnasium.make(ENV.gym_id)
    obs, _ = g.reset(seed=seed)
    rows = []
    for t in range(len(d)):
        before = obs
        obs, r, terminated, truncated, _ = g.step(int(d.a_t[t]))
        rows.append((before, obs, r, terminated))
        if terminated or truncated:
            obs, _ = g.reset()
    return rows


def test_random_data_are_gymnasiums_observations_and_rewards(tmp_path):
    d = transitions.collect(ENV, 600, seed=3)
    rows = replay(d, seed=3)
    for t, (before, after, r, terminated) in enumerate(rows):
        assert torch.equal(d.s_t[t], torch.from_numpy(before.astype(np.float64)))
        assert torch.equal(d.s_tp1[t], torch.from_numpy(after.astype(np.float64)))
        assert float(d.r_t[t]) == r  # Gymnasium's reward, not a formula of ours
        assert bool(d.terminal_t[t]) == terminated
    assert bool(d.terminal_t.any())  # a random lander crashes within 600 steps
    assert set(d.r_t[d.terminal_t].tolist()) <= {
        -100.0,
        100.0,
    }  # a crash or a rest replaces the reward


def test_controller_data_regimes_compose_and_collect():
    for regime, eps in (("expert", 0.05), ("medium", 0.2), ("mixed", 0.05)):
        c = compose_config("env=lunarlander", "dynamics=learned", f"dataset={regime}")
        assert c.dataset.controller == "builtin:heuristic" and c.dataset.epsilon == eps
    ctrl = behaviour.load("builtin:heuristic", ENV)
    d = behaviour.collect(ENV, ctrl, 800, seed=0, epsilon=0.0, random_part=0.0)
    g = gymnasium.make(ENV.gym_id)
    obs, _ = g.reset(seed=0)
    for t in range(len(d)):
        assert torch.equal(d.s_t[t], torch.from_numpy(obs.astype(np.float64)))
        assert int(d.a_t[t]) == heuristic(g, obs)  # epsilon 0: the controller's own actions
        obs, r, terminated, truncated, _ = g.step(int(d.a_t[t]))
        assert float(d.r_t[t]) == r
        if terminated or truncated:
            obs, _ = g.reset()
    # the heuristic lands: a terminal +100 in the logged rewards
    assert float(d.r_t[d.terminal_t].max()) == 100


class Heuristic:
    """Gymnasium's heuristic lander as a batched policy of float64 observations."""

    def __call__(self, s: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(behaviour._heuristic(s.numpy()))


def test_the_evaluation_runs_gymnasium_and_counts_returns_of_200():
    seeds = torch.arange(100, 112)
    result = evaluate.in_gymnasium(Heuristic(), ENV.gym_id, seeds, 1000, 200.0, batch=5)
    returns, lengths = [], []
    for seed in seeds.tolist():  # the same episodes, one at a time
        g = gymnasium.make(ENV.gym_id)
        obs, _ = g.reset(seed=seed)
        total, n = 0.0, 0
        while True:
            obs, r, terminated, truncated, _ = g.step(heuristic(g, obs))
            total, n = total + r, n + 1
            if terminated or truncated:
                break
        returns.append(total)
        lengths.append(n)
    assert result.lengths.tolist() == lengths
    assert result.mean_return == pytest.approx(float(np.mean(returns)), abs=1e-9)
    assert result.success_rate == np.mean(np.array(returns) >= 200)
    assert result.success_rate > 0.5 and result.mean_return > 100  # the heuristic mostly lands
    # a short time limit ends every episode at it, and none reaches 200 that early
    short = evaluate.in_gymnasium(Heuristic(), ENV.gym_id, seeds[:3], 20, 200.0)
    assert short.lengths.tolist() == [20, 20, 20] and short.success_rate == 0


def test_a_q_network_is_scored_in_gymnasium_through_the_backend():
    net = QNetwork((16,), "tanh", torch.Generator().manual_seed(0), state_dim=8, n_actions=4)
    seeds = torch.arange(0, 4)
    a = backends.evaluate(ENV, net, seeds, 200, "numba")
    b = evaluate.in_gymnasium(net.greedy, ENV.gym_id, seeds, 200, 200.0)
    assert a.lengths.tolist() == b.lengths.tolist() and a.mean_return == b.mean_return


@pytest.mark.parametrize(
    "overrides, problem",
    [
        (("dynamics=equations",), "dynamics=equations is invalid with env=lunarlander"),
        (("dynamics=learned", "dynamics.reward=known"), "dynamics.reward=known is invalid with env=lunarlander"),
        (("dynamics=learned", "dynamics.termination=known"), "dynamics.termination=known is invalid"),
        (("dynamics=learned", "eval.survival=true"), "eval.survival=True is invalid with env=lunarlander"),
        (("eval.survival=null",), "eval.survival=None is invalid with env=lunarlander"),
    ],
)  # fmt: skip
def test_a_run_without_the_learned_model_is_refused_before_any_work(overrides, problem):
    with pytest.raises(config.ConfigError, match=problem.replace(".", r"\.")):
        config.validate(compose_config("env=lunarlander", *overrides))


@pytest.mark.slow
def test_a_learned_run_logs_gymnasiums_success_and_return(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    overrides = (
        "env=lunarlander", "dynamics=learned", "dataset=expert", "dataset.size=3000",
        "eval.episodes=4", "eval.steps=300", "rollout.horizon=50", "eval.probe_points=11",
    )  # fmt: skip
    run_id = small_run(uri, tmp_path, *overrides)
    client = MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["env.name"] == "lunarlander"
    for name in ("success_rate", "mean_return", "mean_episode_length", "policy_value"):
        history = client.get_metric_history(run_id, name)
        assert len(history) == 3, name  # experiment=smoke: 3 iterations
        assert all(math.isfinite(m.value) for m in history)
    assert "model_survival" not in run.data.metrics
    # the logged return is Gymnasium's for the logged greedy policy of the last iteration
    last = client.get_metric_history(run_id, "mean_return")[-1].value
    c = compose_config(*overrides)
    net = QNetwork(
        tuple(c.network.hidden), str(c.network.activation), torch.Generator(), state_dim=8,
        n_actions=4,
    )  # fmt: skip
    path = client.download_artifacts(run_id, "checkpoints/q_iter_002.pt", str(tmp_path))
    net.load_state_dict(torch.load(path))
    again = evaluate.in_gymnasium(net.greedy, ENV.gym_id, torch.arange(0, 4), 300, 200.0)
    assert again.mean_return == pytest.approx(last, rel=1e-12)


def traced_policy() -> torch.jit.ScriptModule:
    """A peer's exported policy as d3rlpy's save_policy gives one (a traced function): float32
    observations (B, 8) -> the argmax of a fixed linear map's four values."""
    weight = torch.randn(8, 4, generator=torch.Generator().manual_seed(1))

    def greedy(x: torch.Tensor) -> torch.Tensor:
        return torch.argmax(x @ weight, dim=1)

    return torch.jit.trace(greedy, torch.rand(1, 8))


def test_a_peers_policy_is_scored_in_gymnasium_too():
    from conftest import typed_config
    from qmax.interop import peers

    module = traced_policy()
    c = typed_config("env=lunarlander", "eval.episodes=3", "eval.steps=150", "eval.seed=7")
    got = peers.score_policy(module, ENV, c)
    want = evaluate.in_gymnasium(
        peers.as_policy(module), ENV.gym_id, torch.arange(7, 10), 150, 200.0
    )
    assert got.lengths.tolist() == want.lengths.tolist() and got.mean_return == want.mean_return
    assert got.mean_return is not None and len(got.lengths) == 3
