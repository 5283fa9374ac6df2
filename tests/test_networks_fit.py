"""qmax.method.networks and qmax.method.fit: the hand-written MLP, its backward pass, Adam and early stopping,
checked against plain PyTorch (nn.Sequential, autograd, torch.optim.Adam)."""

import math

import pytest
import torch

from qmax import data
from qmax.envs import cartpole
from qmax.method.fit import fit, mse, split_indices
from qmax.method.networks import QNetwork, inputs

CARTPOLE_SHAPE = {
    "state_dim": 4,
    "n_actions": 2,
}  # the paper's network: 4 state variables, 2 actions

ARCHS = [((64,), "relu"), ((64,), "tanh"), ((32, 16), "relu"), ((32, 16), "tanh")]
ADAM = {"lr": 0.01, "betas": (0.9, 0.999), "eps": 1e-8}


def net_of(hidden=(64,), activation="relu", seed=0) -> QNetwork:
    return QNetwork(hidden, activation, torch.Generator().manual_seed(seed), **CARTPOLE_SHAPE)


@pytest.fixture(scope="module")
def transitions() -> data.Transitions:
    return data.collect(cartpole.ENV, 400, 0)


@pytest.fixture(scope="module")
def xy(transitions):
    """Network inputs [s, a] and reward targets (float32) of a real dataset."""
    return inputs(transitions.s_t, transitions.a_t), transitions.r_t.float()


# -- the network -------------------------------------------------------------------------------
def test_greedy_ties_go_to_action_0(transitions):
    net = net_of()
    net.weights[-1].zero_()
    net.biases[-1].fill_(3.0)  # Q == 3 for every (s, a)
    s = transitions.s_t
    assert bool((net.q_values(s) == 3.0).all())
    assert torch.equal(net.greedy(s), torch.zeros(len(s), dtype=torch.int64))


def test_greedy_is_argmax_of_q(transitions):
    net = net_of(seed=3)
    q = net.q_values(transitions.s_t)
    greedy = net.greedy(transitions.s_t)
    assert torch.equal(greedy, q.argmax(1))
    assert 0 < int(greedy.sum()) < len(greedy)  # both actions occur: the check is informative
    assert torch.equal(net.max_q(transitions.s_t), q.max(1).values)


@pytest.mark.parametrize(("hidden", "activation"), ARCHS)
def test_q_values_agree_with_call_on_inputs(transitions, hidden, activation):
    net = net_of(hidden, activation)
    s = transitions.s_t
    q = net.q_values(s)
    assert q.shape == (len(s), 2) and q.dtype == torch.float32
    for a in (0, 1):
        direct = net(inputs(s, torch.full((len(s),), a)))
        torch.testing.assert_close(q[:, a], direct, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("hidden", "activation"), ARCHS)
def test_state_dict_loads_into_plain_pytorch(tmp_path, xy, hidden, activation):
    x, _ = xy
    net = net_of(hidden, activation)
    expected = net(x)

    module = net.to_module()
    torch.testing.assert_close(module(x).squeeze(-1), expected, rtol=1e-6, atol=1e-6)

    act = torch.nn.ReLU if activation == "relu" else torch.nn.Tanh
    sizes = (5, *hidden, 1)
    layers = []
    for i, o in zip(sizes[:-1], sizes[1:], strict=True):
        layers += [torch.nn.Linear(i, o), act()]
    plain = torch.nn.Sequential(*layers[:-1])
    path = tmp_path / "q.pt"
    torch.save(net.state_dict(), path)
    state = torch.load(path, weights_only=True)
    plain.load_state_dict(state)  # strict: same keys and shapes
    with torch.no_grad():
        torch.testing.assert_close(plain(x).squeeze(-1), expected, rtol=1e-6, atol=1e-6)

    other = net_of(hidden, activation, seed=99)
    assert not torch.equal(other(x), expected)
    other.load_state_dict(state)
    assert torch.equal(other(x), expected)
    assert torch.equal(other.flat, net.flat)


@pytest.mark.parametrize(("hidden", "activation"), ARCHS)
def test_manual_backward_matches_autograd(xy, hidden, activation):
    x, _ = xy
    g = torch.Generator().manual_seed(0)
    y = torch.randn(len(x), generator=g)
    net = net_of(hidden, activation)

    grad = torch.zeros_like(net.flat)
    grad_w, grad_b = net.views(grad)
    acts = net.forward_train(x)
    d = (acts[-1] - y.unsqueeze(1)) * (2.0 / len(x))
    net.backward(acts, d, grad_w, grad_b)

    module = net.to_module()
    loss = torch.nn.functional.mse_loss(module(x).squeeze(-1), y)
    loss.backward()
    linears = [m for m in module if isinstance(m, torch.nn.Linear)]
    assert len(linears) == len(grad_w)
    for layer, lin in enumerate(linears):
        torch.testing.assert_close(grad_w[layer], lin.weight.grad.T, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(grad_b[layer], lin.bias.grad, rtol=1e-4, atol=1e-6)
    assert float(grad.abs().sum()) > 0


# -- Adam, against torch.optim.Adam ------------------------------------------------------------
def reference_fit(module, x, y, *, lr, betas, eps, batch_size, epochs, generator):
    """A plain PyTorch loop: shuffled mini-batches, autograd, torch.optim.Adam."""
    opt = torch.optim.Adam(module.parameters(), lr=lr, betas=betas, eps=eps)
    for _ in range(epochs):
        perm = torch.randperm(len(x), generator=generator)
        for j in range(0, len(x), batch_size):
            idx = perm[j : j + batch_size]
            loss = torch.nn.functional.mse_loss(module(x[idx]).squeeze(-1), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return module


def assert_same_function(net: QNetwork, module: torch.nn.Module, x: torch.Tensor, tol: float):
    with torch.no_grad():
        torch.testing.assert_close(net(x), module(x).squeeze(-1), rtol=tol, atol=tol)
    for (k, ref), ours in zip(module.state_dict().items(), net.state_dict().values(), strict=True):
        torch.testing.assert_close(ours, ref, rtol=tol, atol=tol, msg=k)


@pytest.mark.parametrize(("hidden", "activation"), [((64,), "relu"), ((32, 16), "tanh")])
def test_one_full_batch_epoch_is_one_adam_step(xy, hidden, activation):
    x, y = xy
    net = net_of(hidden, activation)
    module = net.to_module()
    # Validating on the training set: the single full-batch step improves it, so it is kept.
    res = fit(
        net,
        x,
        y,
        x,
        y,
        **ADAM,
        batch_size=len(x),
        patience=10,
        max_epochs=1,
        generator=torch.Generator().manual_seed(0),
        backend="torch",
    )
    reference_fit(
        module,
        x,
        y,
        **ADAM,
        batch_size=len(x),
        epochs=1,
        generator=torch.Generator().manual_seed(0),
    )
    assert res.steps == 1 and res.epochs == 1 and res.best_epoch == 1
    assert_same_function(net, module, x, tol=1e-6)


def test_mini_batch_adam_matches_torch_optim_adam(xy):
    x, y = xy  # 400 rows, batch 64: 7 steps per epoch, the last one with 16 rows
    net = net_of((64,), "relu")
    module = net.to_module()
    start = net.flat.clone()
    epochs = 4
    # Validate on the training set with lr small enough that every epoch improves it, so the
    # returned parameters are those after the last epoch (checked below via best_epoch).
    res = fit(
        net,
        x,
        y,
        x,
        y,
        **ADAM,
        batch_size=64,
        patience=100,
        max_epochs=epochs,
        generator=torch.Generator().manual_seed(5),
        backend="torch",
    )
    reference_fit(
        module,
        x,
        y,
        **ADAM,
        batch_size=64,
        epochs=epochs,
        generator=torch.Generator().manual_seed(5),
    )
    assert res.steps == epochs * math.ceil(len(x) / 64)
    assert res.best_epoch == epochs
    assert not torch.equal(net.flat, start)
    assert_same_function(net, module, x, tol=1e-5)


# -- early stopping ----------------------------------------------------------------------------
def split_xy(xy, seed=0):
    x, y = xy
    tr, va = split_indices(len(x), 0.3, torch.Generator().manual_seed(seed))
    return x[tr], y[tr], x[va], y[va]


def run_fit(net, parts, *, patience, max_epochs, lr=0.05, seed=1):
    return fit(
        net,
        *parts,
        lr=lr,
        betas=(0.9, 0.999),
        eps=1e-8,
        batch_size=32,
        patience=patience,
        max_epochs=max_epochs,
        generator=torch.Generator().manual_seed(seed),
        backend="torch",
    )


def test_early_stopping_restores_the_best_parameters(xy):
    x_tr, y_tr, x_va, y_va = split_xy(xy)
    # Noisy training targets and a large learning rate: the validation error stops improving.
    y_tr = y_tr + 0.3 * torch.randn(len(y_tr), generator=torch.Generator().manual_seed(0))
    parts = (x_tr, y_tr, x_va, y_va)
    patience = 5
    net = net_of()
    start_val = mse(net, x_va, y_va)
    res = run_fit(net, parts, patience=patience, max_epochs=300)
    print(
        f"early stopping: epochs {res.epochs}, best epoch {res.best_epoch}, val {res.val_mse:.5f}"
    )
    assert res.epochs < 300
    assert res.epochs - res.best_epoch == patience
    assert res.best_epoch >= 1 and res.val_mse < start_val
    assert res.val_mse == mse(net, x_va, y_va)  # the returned network is the best one
    assert res.train_mse == mse(net, x_tr, y_tr)

    # Replaying epoch by epoch (same start, same shuffles): the best seen is reached at
    # best_epoch and never beaten before the stop; the returned parameters are exactly those.
    best_seen = []
    for e in range(1, res.epochs + 1):
        replay = net_of()
        best_seen.append(run_fit(replay, parts, patience=10_000, max_epochs=e).val_mse)
        if e == res.best_epoch:
            assert torch.equal(replay.flat, net.flat)
    assert min(best_seen) == res.val_mse
    assert best_seen[res.best_epoch - 1] == res.val_mse
    assert res.best_epoch == 1 or best_seen[res.best_epoch - 2] > res.val_mse
    assert all(a >= b for a, b in zip(best_seen, best_seen[1:], strict=False))


def test_starting_parameters_are_kept_when_nothing_improves(xy):
    x_tr, y_tr, x_va, _ = split_xy(xy)
    net = net_of()
    start = net.flat.clone()
    y_va = net(x_va).detach().clone()  # validation error 0 at the start: cannot improve
    res = run_fit(net, (x_tr, y_tr, x_va, y_va), patience=3, max_epochs=50)
    assert res.best_epoch == 0 and res.epochs == 3 and res.val_mse == 0.0
    assert torch.equal(net.flat, start)


def test_max_epochs_caps_training(xy):
    parts = split_xy(xy)
    res = run_fit(net_of(), parts, patience=10_000, max_epochs=7, lr=0.001)
    assert res.epochs == 7
    assert res.steps == 7 * math.ceil(len(parts[0]) / 32)


def test_split_indices_is_a_seeded_disjoint_cover():
    tr, va = split_indices(1000, 0.3, torch.Generator().manual_seed(0))
    assert len(va) == 300 and len(tr) == 700
    assert torch.equal(torch.sort(torch.cat((tr, va))).values, torch.arange(1000))
    assert torch.equal(tr, tr.sort().values) and torch.equal(va, va.sort().values)
    tr2, va2 = split_indices(1000, 0.3, torch.Generator().manual_seed(0))
    assert torch.equal(tr, tr2) and torch.equal(va, va2)
    _, va3 = split_indices(1000, 0.3, torch.Generator().manual_seed(1))
    assert not torch.equal(va, va3)
    assert len(split_indices(7, 0.3, torch.Generator().manual_seed(0))[1]) == 2
    assert len(split_indices(5, 0.01, torch.Generator().manual_seed(0))[1]) == 1  # never empty
