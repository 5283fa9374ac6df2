"""network.average: the greedy policy of the mean of the last n fitted Q-networks, built as one
wider one-hidden-layer network (so the compiled kernels run it); exact resumes; config rules."""

import pytest
import torch

from conftest import cartpole_loop, compose_config, untimed
from qmax.experiment.config import ConfigError, validate
from qmax.method.networks import QNetwork, average

SMALL = (
    "fit.patience=5", "fit.max_epochs=30", "rollout.horizon=50", "eval.episodes=50",
    "eval.steps=500", "eval.probe_points=101", "iterations=4", "mode=max",
)  # fmt: skip


def test_average_network_is_the_mean_of_the_q_values():
    g = torch.Generator().manual_seed(0)
    nets = [QNetwork((16,), "tanh", g, state_dim=4, n_actions=3) for _ in range(3)]
    s = torch.randn(200, 4, generator=g, dtype=torch.float64)
    mean = average(nets)
    assert mean.hidden == (48,)
    expected = torch.stack([n.q_values(s) for n in nets]).mean(0)
    assert torch.allclose(mean.q_values(s), expected, atol=1e-5)
    assert average(nets[:1]) is nets[0]


@pytest.fixture
def small_data(small_cartpole_data):
    return small_cartpole_data


def run(d, *overrides, on_iteration=None, resume=None):
    return cartpole_loop(d, *SMALL, *overrides, on_iteration=on_iteration, resume=resume)


def test_the_policy_averages_the_last_networks(small_data):
    plain = run(small_data)
    averaged = run(small_data, "network.average=2")
    # iteration 0 has only Q_0 to average: the same numbers; later the policy is the mean net
    assert untimed(plain[0].metrics) == untimed(averaged[0].metrics)
    assert averaged[1].q_state["0.weight"].shape == (128, 5)
    assert plain[1].q_state["0.weight"].shape == (64, 5)
    assert untimed(plain[2].metrics) != untimed(averaged[2].metrics)


def test_resume_with_averaging_is_exact(small_data):
    full = run(small_data, "network.average=3")
    states = []
    run(small_data, "network.average=3", on_iteration=lambda r, s: states.append(s))
    assert len(states[1].history) == 3  # Q_0, Q_1 and Q_2 (fitted at the end of iteration 1)
    resumed = run(small_data, "network.average=3", resume=states[1])
    for a, b in zip(full[2:], resumed, strict=True):
        assert untimed(a.metrics) == untimed(b.metrics)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("mode=fqi", "network.average=2"), "invalid with mode=fqi"),
        (("network.average=2", "network.hidden=[16,16]"), "more than one hidden layer"),
        (("network.average=0",), "integer >= 1"),
    ],
)
def test_average_config_rules(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate(compose_config(*overrides))
