"""targets.actions=all (DESIGN 6.1): a target for every action of every dataset state, the
logged action's from the logged transition, the others' from the model; on the true equations the
logged action's targets are exactly the data-only targets; max mode keeps a running max per
(state, action); the split keeps a state's actions together; resuming is exact."""

import math

import pytest
import torch

from conftest import typed_config
from qmax import data, envs, loop
from qmax.envs import cartpole
from qmax.loop import modes
from qmax.loop import rows as ex
from qmax.method import backends
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel

SMALL = (
    "fit.patience=5", "fit.max_epochs=30", "rollout.horizon=50", "eval.episodes=50",
    "eval.steps=500", "eval.probe_points=101", "iterations=3", "targets.actions=all",
)  # fmt: skip


@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> data.Transitions:
    return data.load_or_collect(cartpole.ENV, tmp_path_factory.mktemp("data"), 1500, 0)


def run(d, *overrides, env=cartpole.ENV, on_iteration=None, resume=None):
    cfg = typed_config(*SMALL, *overrides)
    return loop.run_loop(
        d,
        loop.Settings.of(cfg),
        env=env,
        model=EquationsModel(env),
        on_iteration=on_iteration,
        resume=resume,
    )


def test_rows_are_the_logged_transitions_and_the_models_other_actions(small_data):
    env, n = cartpole.ENV, len(small_data)
    rows = ex.all_action_transitions(EquationsModel(env), small_data, 2)
    logged = ex.logged_rows(small_data, 2)
    assert len(rows) == 2 * n
    for f in ("s_t", "a_t", "r_t", "s_tp1", "terminal_t"):
        assert torch.equal(getattr(rows, f)[logged], getattr(small_data, f)), f
    other = torch.ones(2 * n, dtype=torch.bool)
    other[logged] = False
    s_next = env.step(rows.s_t[other], rows.a_t[other])
    assert torch.equal(rows.s_tp1[other], s_next)
    assert torch.equal(rows.r_t[other], env.reward(rows.s_t[other], rows.a_t[other], s_next))
    assert torch.equal(rows.a_t.view(2, n), torch.tensor([[0] * n, [1] * n]))


def test_state_rows_keep_every_action_of_a_state_in_one_part():
    idx = torch.tensor([0, 3])
    assert ex.state_rows(idx, 5, 3).tolist() == [0, 3, 5, 8, 10, 13]


@pytest.mark.parametrize("mode", ["baseline", "max", "fqi"])
def test_logged_actions_get_exactly_the_data_only_targets(small_data, mode):
    env = cartpole.ENV
    model = EquationsModel(env)
    net = QNetwork((64,), "relu", torch.Generator().manual_seed(0), state_dim=4, n_actions=2)
    net.flat.mul_(3.0)  # a policy that does something
    rows = ex.all_action_transitions(model, small_data, 2)
    logged = ex.logged_rows(small_data, 2)
    boot = modes.Bootstrap(a=net, b=None, clip=None, running_max=False)
    v_rows = backends.next_state_values(model, net, rows, 30, 0.99, "numba")
    v_data = backends.next_state_values(model, net, small_data, 30, 0.99, "numba")
    assert torch.equal(v_rows[logged], v_data)
    y_rows, _ = modes.get(mode).targets(rows, v_rows, None, boot, 0.99)
    y_data, _ = modes.get(mode).targets(small_data, v_data, None, boot, 0.99)
    assert torch.equal(y_rows[logged], y_data)


def test_max_mode_keeps_a_running_max_per_state_and_action(small_data):
    states = []
    results = run(small_data, "mode=max", on_iteration=lambda r, s: states.append(s))
    m = [s.m_data for s in states[:-1]]
    assert m[0].shape == (2 * len(small_data),)
    assert bool((m[1] >= m[0]).all())
    for a, b in zip(results, results[1:], strict=False):
        assert b.metrics["target_mean"] >= a.metrics["target_mean"]
    for r in results:
        assert 0.0 <= r.metrics["target_greedy_agreement"] <= 1.0
        assert math.isfinite(r.metrics["target_mean_logged"])


def test_resume_with_all_action_targets_is_exact(small_data):
    full = run(small_data, "mode=max", "iterations=4")
    states = []
    run(small_data, "mode=max", "iterations=4", on_iteration=lambda r, s: states.append(s))
    resumed = run(small_data, "mode=max", "iterations=4", resume=states[1])
    for a, b in zip(full[2:], resumed, strict=True):
        assert {k: v for k, v in a.metrics.items() if not k.startswith("time_")} == {
            k: v for k, v in b.metrics.items() if not k.startswith("time_")
        }


def test_three_actions(tmp_path):
    env = envs.get("acrobot")
    d = data.load_or_collect(env, tmp_path, 500, 0)
    results = run(d, "mode=max", "env=acrobot", "rollout.horizon=30", "eval.steps=60", env=env)
    assert all(0.0 <= r.metrics["target_greedy_agreement"] <= 1.0 for r in results)
