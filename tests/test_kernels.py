"""The compiled kernels compute what the torch definitions compute (to float rounding), on every
environment: the cart-pole-shaped fast path of the greedy policy and the general one."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from qmax import envs
from qmax.compiled import kernels
from qmax.envs import cartpole
from qmax.method.backends import evaluate as evaluate_greedy
from qmax.method.backends import rollout_values as greedy_rollout_values
from qmax.method.evaluate import evaluate
from qmax.method.fit import fit, split_indices
from qmax.method.networks import QNetwork, action_gap, inputs
from qmax.method.rollout import rollout_values
from qmax.models import EquationsModel

CARTPOLE_SHAPE = {
    "state_dim": 4,
    "n_actions": 2,
}  # the paper's network: 4 state variables, 2 actions
ENV_NAMES = sorted(envs.ENVS)


def spread_states(env, n, seed, widen=1.0):
    """``n`` states around the env's reset distribution, spread ``widen`` times wider."""
    g = torch.Generator().manual_seed(seed)
    s = env.reset_states(n, g)
    centre = s.mean(0)
    noise = (torch.rand(s.shape, generator=g, dtype=torch.float64) * 2 - 1) * widen
    return centre + (s - centre) * widen + noise * 0.1


def net_for(env, activation="relu", seed=3, hidden=(64,)):
    return QNetwork(
        hidden, activation, torch.Generator().manual_seed(seed),
        state_dim=env.state_dim, n_actions=env.n_actions,
    )  # fmt: skip


@pytest.fixture(params=[(e, a) for e in ENV_NAMES for a in ("relu", "tanh")], ids=str)
def env_net(request):
    name, activation = request.param
    env = envs.get(name)
    return env, net_for(env, activation)


def test_kernels_apply_only_to_one_hidden_layer_on_the_equations(env_net):
    """The one rule (qmax.method.backends): numba, one hidden layer, a model that declares kernels."""
    from types import SimpleNamespace

    from qmax.method import backends

    env, net = env_net
    assert backends.compiled_rollouts(net, EquationsModel(env), "numba")
    assert not backends.compiled_rollouts(net, EquationsModel(env), "torch")
    assert not backends.compiled_rollouts(
        net_for(env, hidden=(16, 16)), EquationsModel(env), "numba"
    )
    assert not backends.compiled_rollouts(net, SimpleNamespace(kernels=False), "numba")
    with pytest.raises(ValueError, match="backend must be one of"):
        backends.compiled_rollouts(net, EquationsModel(env), "cuda")


def test_greedy_kernel_matches_torch_where_the_action_gap_is_not_a_rounding_tie(env_net):
    env, net = env_net
    # Unit-normal weights: Q then depends on the state as much as on the action input.
    net.flat.copy_(torch.randn(net.flat.shape, generator=torch.Generator().manual_seed(5)))
    s = torch.randn((20000, env.state_dim), generator=torch.Generator().manual_seed(0)).double()
    q = net.q_values(s)
    clear = action_gap(q) > 1e-5
    assert clear.float().mean() > 0.95
    rows = s[clear][:2000]
    ours = kernels.greedy_actions(env, net, rows)
    assert torch.equal(ours, net.greedy(rows))
    assert len(set(ours.tolist())) >= 2  # an informative sample: the greedy action varies


def test_one_step_rollout_kernel_is_the_reward_of_the_true_step(env_net):
    env, net = env_net
    s = spread_states(env, 5000, 1, widen=5.0)
    clear = action_gap(net.q_values(s)) > 1e-5
    v = kernels.rollout_values(env, net, s, horizon=1, gamma=0.99)
    a = net.greedy(s)
    expected = env.reward(s, a, env.step(s, a))
    assert torch.allclose(v[clear], expected[clear], rtol=0, atol=1e-12)


def test_rollout_kernel_matches_the_generic_rollout(env_net):
    env, net = env_net
    s = spread_states(env, 3000, 2)
    model = EquationsModel(env)
    fast = greedy_rollout_values(model, net, s, 200, 0.97, "numba")
    plain = rollout_values(model, net.greedy, s, 200, 0.97)
    same = (fast - plain).abs() <= 1e-9
    # Rows whose trajectories pass a near-tie of Q may take another action: rare, not wrong.
    assert same.double().mean() > 0.97
    assert abs(float(fast.mean() - plain.mean())) < 1e-2 * float(plain.mean().abs())


def test_evaluation_kernel_matches_the_generic_evaluator(env_net):
    env, net = env_net
    start = env.reset_states(500, torch.Generator().manual_seed(0))
    fast = evaluate_greedy(env, net, start, 1000, "numba")
    plain = evaluate(net.greedy, EquationsModel(env), start, 1000, success=env.success)
    assert (fast.lengths == plain.lengths).double().mean() > 0.97
    assert fast.success_rate == pytest.approx(plain.success_rate, abs=0.03)
    assert fast.mean_episode_length == pytest.approx(plain.mean_episode_length, rel=0.03)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_lanes_give_each_row_what_it_gets_alone(name):
    """The rollout and episode kernels advance kernels.LANES rows together, refilling a lane as
    its row ends: a row's result does not depend on its lane, on its neighbours, on the order of
    the rows or on how many there are (the same compiled code, so bit for bit)."""
    env = envs.get(name)
    net = net_for(env)
    # 23 rows, not a multiple of the lanes (idle lanes at the end), spread so they end apart
    s = spread_states(env, 23, 4, widen=20.0 if name == "acrobot" else 2.0)
    values = kernels.rollout_values(env, net, s, horizon=150, gamma=0.99)
    lengths, ended = kernels.episode_lengths(env, net, s, 300)
    assert len(set(lengths.tolist())) > 3  # rows end at different steps: lanes are refilled
    alone = [kernels.rollout_values(env, net, s[i : i + 1], 150, 0.99) for i in range(len(s))]
    assert torch.equal(values, torch.cat(alone))
    back = torch.arange(len(s) - 1, -1, -1)
    assert torch.equal(kernels.rollout_values(env, net, s[back], 150, 0.99), values[back])
    rev_lengths, rev_ended = kernels.episode_lengths(env, net, s[back], 300)
    assert torch.equal(rev_lengths, lengths[back]) and torch.equal(rev_ended, ended[back])
    for i in (0, 7, 22):
        one = kernels.episode_lengths(env, net, s[i : i + 1], 300)
        assert (int(one[0]), bool(one[1])) == (int(lengths[i]), bool(ended[i]))
    # nothing to do: no rows, no steps
    assert kernels.rollout_values(env, net, s[:0], 150, 0.99).shape == (0,)
    no_horizon = kernels.rollout_values(env, net, s, 0, 0.99)
    assert torch.equal(no_horizon, torch.zeros(len(s), dtype=torch.float64))
    zero_len, zero_ended = kernels.episode_lengths(env, net, s, 0)
    assert not zero_len.any() and not zero_ended.any()


@pytest.mark.parametrize("name", ENV_NAMES)
def test_a_floor_stops_rows_only_where_the_running_max_keeps_its_value(name):
    """rollout_values(..., floor): a row may come back -inf, and only where its value cannot
    exceed its floor (the env's reward bound); max(floor, .) is then bit for bit the same."""
    env = envs.get(name)
    net = net_for(env)
    s = spread_states(env, 400, 5, widen=20.0 if name == "acrobot" else 2.0)
    v = kernels.rollout_values(env, net, s, 150, 0.99)
    assert env.reward_max is not None
    g = torch.Generator().manual_seed(1)
    shifts = (torch.rand(len(s), generator=g, dtype=torch.float64) - 0.5) * 2.0
    pruned = 0
    for floor in (
        v - 1,
        v - 1e-12,
        v,
        v + 1e-12,
        v + 0.5,
        v + 50 * shifts,
        v.max() + 0 * v,
        v + 100,
    ):
        out = kernels.rollout_values(env, net, s, 150, 0.99, floor=floor)
        kept = out != -torch.inf
        assert torch.equal(out[kept], v[kept])  # a row either runs to its end or gives -inf
        assert torch.equal(torch.maximum(floor, out), torch.maximum(floor, v))
        pruned += int((~kept).sum())
    assert pruned > len(s) // 2  # the bound does stop rows
    never = kernels.rollout_values(env, net, s, 150, 0.99, floor=torch.full_like(v, -torch.inf))
    assert torch.equal(never, v)
    always = kernels.rollout_values(env, net, s, 150, 0.99, floor=torch.full_like(v, torch.inf))
    _, first_step_ends = kernels.episode_lengths(env, net, s, 1)
    assert torch.equal(always != -torch.inf, first_step_ends)  # the others stop at once
    nan = kernels.rollout_values(env, net, s, 150, 0.99, floor=torch.full_like(v, torch.nan))
    assert torch.equal(nan, v)  # no floor


def constant_action_net(env, action: int) -> QNetwork:
    """A network whose greedy action is ``action`` everywhere (Q grows with the action input for
    the last action, shrinks for the first; hidden units see only the action input)."""
    net = net_for(env, hidden=(8,), seed=0)
    net.flat.zero_()
    w = net.weights
    sign = 1.0 if action == env.n_actions - 1 else -1.0
    w[0][env.state_dim].fill_(sign)  # relu(sign * a)
    w[1].fill_(1.0)
    if action not in (0, env.n_actions - 1):
        raise ValueError("only the first or last action")
    return net


def test_evaluation_kernel_counts_success_by_the_env_definition():
    # Cart-pole, always pushing right, fails before 5000 steps: no success.
    env = cartpole.ENV
    net = constant_action_net(env, 1)
    start = env.reset_states(20, torch.Generator().manual_seed(0))
    fast = evaluate_greedy(env, net, start, 5000, "numba")
    plain = evaluate(net.greedy, EquationsModel(env), start, 5000, success="survive")
    assert torch.equal(fast.lengths, plain.lengths)
    assert fast.success_rate == 0.0 and int(fast.lengths.max()) < 5000
    # Mountain car, always pushing right from the valley, never reaches the goal in 200 steps
    # (it must swing): no success, every length is the cap.
    env = envs.get("mountaincar")
    start = env.reset_states(20, torch.Generator().manual_seed(0))
    fast = evaluate_greedy(env, constant_action_net(env, 2), start, 200, "numba")
    assert fast.success_rate == 0.0 and bool((fast.lengths == 200).all())
    # ... and with enough steps a goal task counts the episodes that reached the goal.
    policy = energy_pumping_mountaincar_policy
    plain = evaluate(policy, EquationsModel(env), start, 200, success="goal")
    assert plain.success_rate == 1.0 and int(plain.lengths.max()) < 200


def energy_pumping_mountaincar_policy(s: torch.Tensor) -> torch.Tensor:
    """Push in the direction of the velocity (the textbook swing-up): reaches the goal."""
    return torch.where(s[:, 1] >= 0, 2, 0)


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_fit_kernel_follows_the_torch_fit(activation):
    g = torch.Generator().manual_seed(4)
    s = (torch.rand(3000, 4, generator=g, dtype=torch.float64) * 2 - 1) * torch.tensor(
        (1.0, 1.0, 0.15, 1.0), dtype=torch.float64
    )
    a = (s[:, 2] > 0).long()
    x = inputs(s, a)
    y = cartpole.reward(cartpole.step(s, a)).float() * 10 + s[:, 3].float()
    g = torch.Generator().manual_seed(0)
    tr, va = split_indices(len(x), 0.3, g)
    nets, results = [], []
    for backend in ("torch", "numba"):
        net = QNetwork((64,), activation, torch.Generator().manual_seed(1), **CARTPOLE_SHAPE)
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


@pytest.mark.parametrize("activation", ["relu", "tanh"])
def test_fit_epoch_of_rows_together_is_the_row_by_row_epoch_bit_for_bit(activation):
    """kernels.FIT_ROWS rows share one pass over the gradient: the same sums in the same order."""
    net = net_for(envs.get("cartpole"), activation, hidden=(16,))
    g = torch.Generator().manual_seed(4)
    x = inputs(
        spread_states(envs.get("cartpole"), 203, 6), torch.randint(0, 2, (203,), generator=g)
    )
    x, y = x.numpy(), torch.rand(203, generator=g).float().numpy() * 10
    act = kernels.RELU if activation == "relu" else kernels.TANH
    results = []
    for rows in (1, kernels.FIT_ROWS, 3):
        epoch, _ = kernels.fit_epoch_kernel(5, 16, act, kernels.ACTION_INPUT, 1, rows)
        flat = net.flat.numpy().copy()
        grad, m, v, t = np.zeros_like(flat), np.zeros_like(flat), np.zeros_like(flat), 0
        for _ in range(3):  # batches of 50: 2 rows left over in each, 3 in the last (203 rows)
            perm = torch.randperm(203, generator=torch.Generator().manual_seed(t)).numpy()
            t = epoch(flat, grad, m, v, t, x, y, perm, 50, 0.01, 0.9, 0.999, 1e-8)
        results.append(flat)
    assert not np.array_equal(results[0], net.flat.numpy())  # it trained
    assert np.array_equal(results[0], results[1]) and np.array_equal(results[0], results[2])


def test_unknown_backend_is_refused():
    net = QNetwork((4,), "relu", torch.Generator().manual_seed(0), **CARTPOLE_SHAPE)
    x = torch.zeros(10, 5)
    y = torch.zeros(10)
    with pytest.raises(ValueError, match="backend must be one of"):
        fit(net, x, y, x, y, lr=0.01, betas=(0.9, 0.999), eps=1e-8, batch_size=5, patience=1,
            max_epochs=1, generator=torch.Generator(), backend="cuda")  # fmt: skip


@pytest.mark.parametrize(("n_actions", "activation"), [(2, "relu"), (3, "tanh")])
def test_cql_fit_kernel_follows_the_autograd_fit(n_actions, activation):
    g = torch.Generator().manual_seed(4)
    s = torch.rand(1500, 4, generator=g, dtype=torch.float64) * 2 - 1
    a = torch.randint(0, n_actions, (1500,), generator=g)
    x = inputs(s, a)
    y = (s[:, 0] * 3 + a.double()).float()
    tr, va = split_indices(len(x), 0.3, torch.Generator().manual_seed(0))
    nets, results = [], []
    for backend in ("torch", "numba"):
        net = QNetwork(
            (32,), activation, torch.Generator().manual_seed(1), state_dim=4, n_actions=n_actions
        )
        r = fit(
            net, x[tr], y[tr], x[va], y[va], lr=0.01, betas=(0.9, 0.999), eps=1e-8,
            batch_size=100, patience=100, max_epochs=15, generator=torch.Generator().manual_seed(2),
            backend=backend, cql_alpha=2.0,
        )  # fmt: skip
        nets.append(net)
        results.append(r)
    torch_r, numba_r = results
    assert torch_r.steps == numba_r.steps
    assert numba_r.val_mse == pytest.approx(torch_r.val_mse, rel=1e-3)
    assert numba_r.val_cql_gap == pytest.approx(torch_r.val_cql_gap, rel=1e-3)
    assert np.allclose(nets[0].flat.numpy(), nets[1].flat.numpy(), atol=1e-3)


def test_generated_kernels_are_cached_on_disk_for_the_next_process(tmp_path):
    """The first process compiles the generated modules, a second one loads them from disk."""
    code = (
        "import json, torch; from qmax import envs; from qmax.compiled import kernels; from qmax.method.networks import QNetwork;"
        "env = envs.get('cartpole');"
        "net = QNetwork((8,), 'relu', torch.Generator().manual_seed(0), state_dim=4, n_actions=2);"
        "s = env.reset_states(5, torch.Generator().manual_seed(0));"
        "v = kernels.rollout_values(env, net, s, 20, 0.9);"
        "k = kernels.for_env(env, kernels.RELU, 8, identity=True);"
        "print(json.dumps({'v': v.tolist(), 'hits': sum(k.rollout.stats.cache_hits.values()),"
        " 'misses': sum(k.rollout.stats.cache_misses.values())}))"
    )
    env = {**os.environ, "QMAX_KERNEL_DIR": str(tmp_path)}
    runs = [
        json.loads(
            subprocess.run(
                [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
            ).stdout.splitlines()[-1]
        )
        for _ in range(2)
    ]
    assert runs[0]["misses"] == 1 and runs[0]["hits"] == 0
    assert runs[1]["hits"] == 1 and runs[1]["misses"] == 0
    assert runs[0]["v"] == runs[1]["v"]
    assert len(list(tmp_path.glob("qmax_kernel_cartpole_*.py"))) == 1


def test_a_generated_module_is_named_by_what_it_depends_on():
    a = kernels._generated("probe_test", "X = 1\n")
    b = kernels._generated("probe_test", "X = 2\n")
    assert (a.X, b.X) == (1, 2) and a.__name__ != b.__name__
    assert kernels._generated("probe_test", "X = 1\n") is a


def test_the_cql_epoch_compiles_the_generated_epochs_adam_step(monkeypatch):
    """One Adam rule: ``_fit_epoch`` (compiled as written) has ``ADAM_STEP``'s lines, in order,
    and so has a generated epoch (``fit_epoch_kernel``'s source, not compiled here)."""
    import inspect
    import types

    def stripped(text: str) -> list[str]:
        return [line.strip() for line in text.splitlines() if line.strip()]

    def contains(lines: list[str], run: list[str]) -> bool:
        return any(lines[i : i + len(run)] == run for i in range(len(lines)))

    step = [line.strip() for line in kernels.ADAM_STEP]
    assert contains(stripped(inspect.getsource(kernels._fit_epoch.py_func)), step)
    sources = {}

    def generated(name, source, depends_on=()):
        sources[name] = source
        return types.SimpleNamespace(epoch=None, mse=None)

    monkeypatch.setattr(kernels, "_generated", generated)
    kernels.fit_epoch_kernel.__wrapped__(5, 16, kernels.RELU, kernels.ACTION_INPUT, 1, 0)
    (source,) = sources.values()
    assert contains(stripped(source), step)


def test_kernel_codes_come_from_the_network_and_the_activation_table():
    from qmax import choices
    from qmax.method import activations

    assert (kernels.RELU, kernels.TANH) == (0, 1)  # the generated sources' branches
    assert set(activations.KERNEL) == set(choices.ACTIVATIONS)
    assert (kernels.ACTION_INPUT, kernels.PER_ACTION) == (0, 1)
    g = torch.Generator().manual_seed(0)
    net = QNetwork((8,), "tanh", g, state_dim=3, n_actions=4, head="per_action")
    assert kernels._shape(net) == (3, 4, kernels.TANH, 8, kernels.PER_ACTION)
