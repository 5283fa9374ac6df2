"""network.head=per_action: an MLP on the state with one output per action. The torch network's
forward, backward and q_values agree with each other and with a plain nn.Module; the compiled
greedy policy and fit epoch follow the torch ones; it composes with normalize, average and the
all-action targets; a resume is exact."""

import pytest
import torch

from conftest import cartpole_loop, untimed
from qmax import envs
from qmax.compiled import kernels
from qmax.method.fit import fit
from qmax.method.networks import Normalizer, QNetwork, action_gap, average, inputs

SMALL = (
    "fit.patience=5", "fit.max_epochs=30", "rollout.horizon=50", "eval.episodes=50",
    "eval.steps=500", "eval.probe_points=101", "iterations=3", "mode=max",
    "network.head=per_action",
)  # fmt: skip


def per_action_net(seed=0, n_actions=2, hidden=(64,), activation="relu"):
    g = torch.Generator().manual_seed(seed)
    return QNetwork(hidden, activation, g, state_dim=4, n_actions=n_actions, head="per_action")


def test_shapes_and_a_plain_module_agree():
    net = per_action_net(n_actions=3, hidden=(16, 8))
    assert net.sizes == (4, 16, 8, 3)
    s = torch.randn(300, 4, dtype=torch.float64)
    q = net.q_values(s)
    assert q.shape == (300, 3)
    module = net.to_module()
    assert torch.allclose(module(s.float()), q, atol=1e-6)
    a = torch.randint(0, 3, (300,))
    assert torch.equal(net(inputs(s, a)), q.gather(1, a[:, None]).squeeze(1))


def test_backward_is_autograd_of_the_logged_actions_output():
    net = per_action_net(n_actions=3, hidden=(16,), activation="tanh")
    s = torch.randn(50, 4, dtype=torch.float64)
    a = torch.randint(0, 3, (50,))
    y = torch.randn(50)
    x = inputs(s, a)
    grad = torch.zeros_like(net.flat)
    grad_w, grad_b = net.views(grad)
    acts = net.forward_train(x)
    net.backward(acts, 2 * (acts[-1] - y[:, None]) / 50, grad_w, grad_b)
    flat = net.flat.clone().requires_grad_(True)
    loss = (net.forward_train(x, flat)[-1].squeeze(1) - y).square().mean()
    loss.backward()
    assert torch.allclose(grad, flat.grad, atol=1e-6)


def test_compiled_greedy_matches_torch_where_the_gap_is_clear():
    env = envs.get("acrobot")  # 3 actions
    net = QNetwork(
        (64,), "relu", torch.Generator().manual_seed(1), state_dim=4, n_actions=3,
        head="per_action",
    )  # fmt: skip
    net.flat.copy_(torch.randn(net.flat.shape, generator=torch.Generator().manual_seed(2)))
    s = torch.randn(5000, 4, dtype=torch.float64)
    clear = action_gap(net.q_values(s)) > 1e-4
    assert clear.double().mean() > 0.95
    ours = kernels.greedy_actions(env, net, s[clear])
    assert torch.equal(ours, net.greedy(s[clear]))
    assert len(set(ours.tolist())) == 3  # every action occurs: the output biases count


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_compiled_fit_follows_the_torch_fit(activation):
    s = torch.randn(3000, 4, dtype=torch.float64)
    a = torch.randint(0, 2, (3000,))
    x = inputs(s, a)
    y = torch.sin(s[:, 2] * 3).float() + a.float()
    nets = []
    for backend in ("torch", "numba"):
        net = per_action_net(seed=4, activation=activation)
        fit(
            net, x[:2400], y[:2400], x[2400:], y[2400:], lr=0.01, betas=(0.9, 0.999), eps=1e-8,
            batch_size=100, patience=100, max_epochs=5, generator=torch.Generator().manual_seed(5),
            backend=backend,
        )  # fmt: skip
        nets.append(net)
    assert torch.allclose(nets[0].flat, nets[1].flat, atol=1e-4)
    assert not torch.equal(nets[0].flat, per_action_net(seed=4, activation=activation).flat)


def test_normalizer_leaves_the_action_column_an_index():
    s = torch.randn(100, 4, dtype=torch.float64) * 3 + 1
    r = torch.rand(100, dtype=torch.float64)
    norm = Normalizer.of(s, r, 3, 0.99, "per_action")
    assert float(norm.shift[4]) == 0.0 and float(norm.scale[4]) == 1.0
    x = norm.inputs(inputs(s, torch.full((100,), 2)))
    assert torch.equal(x[:, 4], torch.full((100,), 2.0))


def test_average_of_per_action_networks_is_the_mean():
    nets = [per_action_net(seed=k, n_actions=3, hidden=(8,)) for k in range(3)]
    s = torch.randn(100, 4, dtype=torch.float64)
    mean = average(nets)
    assert mean.head == "per_action" and mean.hidden == (24,)
    assert torch.allclose(mean.q_values(s), torch.stack([n.q_values(s) for n in nets]).mean(0),
                          atol=1e-5)  # fmt: skip


@pytest.fixture
def small_data(small_cartpole_data):
    return small_cartpole_data


def run(d, *overrides, on_iteration=None, resume=None):
    return cartpole_loop(d, *SMALL, *overrides, on_iteration=on_iteration, resume=resume)


def test_the_loop_runs_the_head_with_every_other_lever(small_data):
    both = run(small_data, "targets.actions=all", "network.normalize=true", "network.average=2",
               "eval.survival=true")  # fmt: skip
    assert both[-1].q_state["0.weight"].shape == (128, 4)  # 2 x 64 hidden units on s alone
    assert both[-1].q_state["2.weight"].shape == (2, 128)  # one output per action
    for key in ("target_greedy_agreement", "action_gap_over_rmse", "model_survival"):
        assert all(key in r.metrics for r in both)
    plain = run(small_data, "network.head=action_input")
    assert untimed(plain[1].metrics) != untimed(run(small_data)[1].metrics)


def test_the_compiled_and_torch_loops_agree(small_data):
    fast = run(small_data)
    slow = run(small_data, "backend=torch")
    for f, s in zip(fast, slow, strict=True):
        assert f.metrics["target_mean"] == pytest.approx(s.metrics["target_mean"], rel=1e-3)
        assert f.metrics["fit_epochs"] == s.metrics["fit_epochs"]


def test_resume_is_exact(small_data):
    full = run(small_data)
    states = []
    run(small_data, on_iteration=lambda r, st: states.append(st))
    resumed = run(small_data, resume=states[0])
    assert [untimed(r.metrics) for r in resumed] == [untimed(r.metrics) for r in full[1:]]
