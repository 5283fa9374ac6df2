"""network.normalize: the input standardisation and target scale, computed from the dataset,
applied the same way by the torch network and the compiled greedy kernel, and carried by every
checkpoint; the loop regresses normalised targets and reports its errors in the targets' units."""

import numpy as np
import pytest
import torch

from conftest import compose_config, typed_config
from qmax import data, envs, loop
from qmax.compiled import kernels
from qmax.envs import cartpole
from qmax.experiment.config import ConfigError, validate
from qmax.method.networks import Normalizer, QNetwork, action_gap, inputs
from qmax.models import EquationsModel


def test_normalizer_of_the_dataset_by_hand():
    s = torch.tensor([[0.0, 10.0], [2.0, 10.0], [4.0, 40.0]], dtype=torch.float64)
    r = torch.tensor([0.5, -2.0, 1.0], dtype=torch.float64)
    norm = Normalizer.of(s, r, n_actions=3, gamma=0.9)
    assert norm.shift.tolist() == pytest.approx([2.0, 20.0, 1.0])  # means, (A - 1) / 2
    assert norm.scale.tolist() == pytest.approx([1 / 2.0, 1 / np.sqrt(300.0), 1.0])
    assert norm.out_scale == pytest.approx(2.0 / (1 - 0.9))  # max |r| / (1 - gamma)
    x = inputs(s[:1], torch.tensor([2]))
    assert norm.inputs(x)[0].tolist() == pytest.approx([-1.0, -10 / np.sqrt(300.0), 1.0], rel=1e-6)


@pytest.fixture
def normalized_net():
    g = torch.Generator().manual_seed(0)
    s = torch.randn(500, 4, generator=g, dtype=torch.float64) * torch.tensor([1.0, 2.0, 0.1, 3.0])
    net = QNetwork((32,), "relu", torch.Generator().manual_seed(1), state_dim=4, n_actions=2)
    net.flat.copy_(torch.randn(net.flat.shape, generator=g))
    net.normalizer = Normalizer.of(s, torch.rand(500, generator=g, dtype=torch.float64), 2, 0.99)
    return net, s


def test_q_values_are_the_mlp_on_normalised_inputs(normalized_net):
    net, s = normalized_net
    norm = net.normalizer
    q = net.q_values(s)
    for a in (0, 1):
        x = inputs(s, torch.full((len(s),), a))
        # float32 sums in another order, with cancellation: agree to 1e-5 of the output's size
        tol = 1e-5 * float(q.abs().max())
        assert torch.allclose(q[:, a], net(norm.inputs(x)) * norm.out_scale, rtol=0, atol=tol)


def test_kernel_greedy_applies_the_same_normalisation(normalized_net):
    net, s = normalized_net
    clear = action_gap(net.q_values(s)) > 1e-3
    ours = kernels.greedy_actions(envs.get("cartpole"), net, s[clear])
    assert torch.equal(ours, net.greedy(s[clear]))
    assert 0.1 < float(ours.double().mean()) < 0.9  # both actions occur


def test_checkpoints_carry_the_normalizer(normalized_net):
    net, s = normalized_net
    state = net.state_dict()
    assert {"normalizer.shift", "normalizer.scale", "normalizer.out_scale"} <= set(state)
    fresh = QNetwork((32,), "relu", torch.Generator(), state_dim=4, n_actions=2)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.q_values(s), net.q_values(s))
    net.normalizer = None  # without one, the state dict is plain nn.Sequential's
    assert sorted(net.state_dict()) == ["0.bias", "0.weight", "2.bias", "2.weight"]


def test_loop_with_normalisation(tmp_path):
    d = data.load_or_collect(cartpole.ENV, tmp_path, 1500, 0)
    cfg = typed_config(
        "network.normalize=true", "mode=max", "fit.patience=5", "fit.max_epochs=40",
        "rollout.horizon=50", "eval.episodes=50", "eval.steps=500", "eval.probe_points=101",
        "iterations=3",
    )  # fmt: skip
    results = loop.run_loop(
        d, loop.Settings.of(cfg), env=cartpole.ENV, model=EquationsModel(cartpole.ENV)
    )
    for r in results:
        assert "normalizer.out_scale" in r.q_state
        assert float(r.q_state["normalizer.out_scale"]) == pytest.approx(
            float(d.r_t.abs().max()) / (1 - 0.99)
        )
    # fit errors in the targets' units: Q_0 regresses rewards of at most 1
    assert 0 < results[0].metrics["fit_val_mse"] < 1
    assert results[2].metrics["target_mean"] > results[0].metrics["target_mean"]


def test_normalize_with_cql_is_refused():
    with pytest.raises(ConfigError, match="network.normalize=true is invalid with fqi.cql_alpha"):
        validate(compose_config("mode=fqi", "network.normalize=true", "fqi.cql_alpha=1"))
