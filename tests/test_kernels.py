"""The compiled kernels compute what the torch definitions compute (to float rounding)."""

import numpy as np
import pytest
import torch

from qmax import cartpole, kernels
from qmax.evaluate import evaluate
from qmax.experiment import RolloutSettings, evaluate_greedy, greedy_rollout_values
from qmax.fit import fit, split_indices
from qmax.networks import QNetwork, inputs
from qmax.rollout import rollout_values


def random_states(n, seed, scale=(1.0, 1.0, 0.15, 1.0)):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 4, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(
        scale, dtype=torch.float64
    )


@pytest.fixture(params=["relu", "tanh"])
def net(request):
    return QNetwork((64,), request.param, torch.Generator().manual_seed(3))


def test_kernels_apply_only_to_one_hidden_layer_on_the_true_model(net):
    assert kernels.applies(net, cartpole.TrueModel())
    assert not kernels.applies(
        QNetwork((16, 16), "relu", torch.Generator().manual_seed(0)), cartpole.TrueModel()
    )
    assert not kernels.applies(net, lambda s, a: None)


def test_greedy_kernel_matches_torch_where_the_action_gap_is_not_a_rounding_tie(net):
    s = random_states(20000, 0)
    q = net.q_values(s)
    clear = (q[:, 1] - q[:, 0]).abs() > 1e-5
    assert clear.float().mean() > 0.95
    flat, n_h, act = kernels._layout(net)
    ours = torch.tensor([kernels._greedy(flat, n_h, act, *row) for row in s[clear][:2000].tolist()])
    assert torch.equal(ours, net.greedy(s[clear][:2000]))


def test_one_step_rollout_kernel_is_the_reward_of_the_true_step(net):
    s = random_states(5000, 1)
    q = net.q_values(s)
    clear = (q[:, 1] - q[:, 0]).abs() > 1e-5
    v = kernels.rollout_values_true(net, s, horizon=1, gamma=0.99)
    expected = cartpole.reward(cartpole.step(s, net.greedy(s)))
    assert torch.allclose(v[clear], expected[clear], rtol=0, atol=1e-12)


def test_rollout_kernel_matches_the_generic_rollout(net):
    s = random_states(3000, 2, scale=(0.5, 0.5, 0.05, 0.5))
    fast = greedy_rollout_values(cartpole.TrueModel(), net, s, RolloutSettings(200, 0.97), "numba")
    plain = rollout_values(cartpole.TrueModel(), net.greedy, s, 200, 0.97)
    same = (fast - plain).abs() <= 1e-9
    # Rows whose trajectories pass a near-tie of Q may take another action: rare, not wrong.
    assert same.double().mean() > 0.97
    assert abs(float(fast.mean() - plain.mean())) < 1e-2 * float(plain.mean().abs())


def test_evaluation_kernel_matches_the_generic_evaluator(net):
    start = cartpole.reset_states(500, torch.Generator().manual_seed(0))
    fast = evaluate_greedy(net, start, 1000, "numba")
    plain = evaluate(net.greedy, cartpole.TrueModel(), start, 1000)
    assert (fast.lengths == plain.lengths).double().mean() > 0.97
    assert fast.success_rate == pytest.approx(plain.success_rate, abs=0.03)
    assert fast.mean_episode_length == pytest.approx(plain.mean_episode_length, rel=0.03)


def test_evaluation_kernel_counts_success_as_never_terminal():
    # A network whose greedy action is always 1 pushes right until it fails: length < steps.
    net = QNetwork((8,), "relu", torch.Generator().manual_seed(0))
    net.flat.zero_()
    w, b = net.weights, net.biases
    w[0][4].fill_(1.0)  # hidden units see the action input only
    w[1].fill_(1.0)  # Q(s, 1) = 8 > Q(s, 0) = 0
    start = cartpole.reset_states(20, torch.Generator().manual_seed(0))
    fast = evaluate_greedy(net, start, 5000, "numba")
    plain = evaluate(net.greedy, cartpole.TrueModel(), start, 5000)
    assert torch.equal(fast.lengths, plain.lengths)
    assert fast.success_rate == 0.0 and int(fast.lengths.max()) < 5000
    del b


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_fit_kernel_follows_the_torch_fit(activation):
    s = random_states(3000, 4)
    a = (s[:, 2] > 0).long()
    x = inputs(s, a)
    y = cartpole.reward(cartpole.step(s, a)).float() * 10 + s[:, 3].float()
    g = torch.Generator().manual_seed(0)
    tr, va = split_indices(len(x), 0.3, g)
    nets, results = [], []
    for backend in ("torch", "numba"):
        net = QNetwork((64,), activation, torch.Generator().manual_seed(1))
        r = fit(
            net, x[tr], y[tr], x[va], y[va], lr=0.01, betas=(0.9, 0.999), eps=1e-8,
            batch_size=100, patience=100, max_epochs=20, generator=torch.Generator().manual_seed(2),
            backend=backend,
        )  # fmt: skip
        nets.append(net)
        results.append(r)
    torch_r, numba_r = results
    assert torch_r.steps == numba_r.steps == 20 * 21  # 2100 rows in batches of 100, 20 epochs
    assert numba_r.val_mse == pytest.approx(torch_r.val_mse, rel=1e-3)
    assert np.allclose(nets[0].flat.numpy(), nets[1].flat.numpy(), atol=1e-3)
    assert numba_r.val_mse < 0.75 * float(((y[va] - y[tr].mean()) ** 2).mean())  # it did learn


def test_unknown_backend_is_refused():
    net = QNetwork((4,), "relu", torch.Generator().manual_seed(0))
    x = torch.zeros(10, 5)
    y = torch.zeros(10)
    with pytest.raises(ValueError, match="backend must be one of"):
        fit(net, x, y, x, y, lr=0.01, betas=(0.9, 0.999), eps=1e-8, batch_size=5, patience=1,
            max_epochs=1, generator=torch.Generator(), backend="cuda")  # fmt: skip
