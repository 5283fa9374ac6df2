"""The one-file statement of the method (qmax.reference) as the oracle of the fast paths: on small
configs, the torch and the compiled paths give the reference's greedy actions, rollout values
and episode lengths, and the loop's logged target means, policy values and success rates are
what the reference computes from the loop's own networks, in every mode."""

import pytest
import torch

from conftest import cartpole_loop
from qmax import envs, reference
from qmax.method import backends
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel

BACKENDS = ("torch", "numba")


def random_net(env, seed: int) -> QNetwork:
    g = torch.Generator().manual_seed(seed)
    return QNetwork((16,), "relu", g, state_dim=env.state_dim, n_actions=env.n_actions)


@pytest.mark.parametrize("name", sorted(envs.ENVS))
@pytest.mark.parametrize("backend", BACKENDS)
def test_rollouts_and_episodes_are_the_references(name, backend):
    env = envs.get(name)
    net = random_net(env, 3)
    ref = reference.QNet.of(net)
    s_0 = env.reset_states(64, torch.Generator().manual_seed(1))
    assert torch.equal(ref.greedy(s_0), net.greedy(s_0))
    model = EquationsModel(env)
    got = backends.rollout_values(model, net, s_0, 40, 0.99, backend)
    want = reference.rollout_values(env, ref.greedy, s_0, 40, 0.99)
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    lengths, _ = backends.episodes(model, net, s_0, 200, backend)
    _, ref_lengths = reference.evaluate(env, ref.greedy, s_0, 200)
    assert torch.equal(lengths, ref_lengths)


@pytest.mark.parametrize("mode", ["baseline", "max", "fqi"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_the_loops_numbers_are_the_references_from_its_own_networks(
    small_cartpole_data, mode, backend
):
    """Each iteration's Q_i as the loop logged it: the reference's targets (Eq. 2, 5, 6, the
    running max carried over the iterations), policy value and success rate from it are the
    loop's metrics."""
    d = small_cartpole_data
    steps, episodes, horizon = 300, 10, 25
    overrides = (
        f"mode={mode}", f"backend={backend}", "iterations=4", f"rollout.horizon={horizon}",
        f"eval.episodes={episodes}", f"eval.steps={steps}", "fit.max_epochs=15", "fit.patience=3",
        "network.hidden=[16]", "eval.probe_points=5",
    )  # fmt: skip
    results = cartpole_loop(d, *overrides)
    env = envs.get("cartpole")
    starts = env.reset_states(episodes, torch.Generator().manual_seed(0))
    m = None
    for r in results:
        net = random_net(env, 0)
        net.load_state_dict(r.q_state)
        it = reference.iteration(env, d, reference.QNet.of(net), mode, m, horizon, 0.99)
        m = it.m
        got = r.metrics
        # fqi's targets are the float32 network's values: the same to float32's rounding
        rel = 1e-6 if mode == "fqi" else 1e-9
        assert got["target_mean"] == pytest.approx(it.target_mean, rel=rel), r.iteration
        assert got["policy_value"] == pytest.approx(it.policy_value, rel=1e-9), r.iteration
        success, _ = reference.evaluate(env, reference.QNet.of(net).greedy, starts, steps)
        assert got["success_rate"] == success, r.iteration
