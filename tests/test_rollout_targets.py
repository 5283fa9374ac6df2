"""qmax.method.rollout (Eq. 4) against discounted sums stepped through Gymnasium, and qmax.method.targets
(Eq. 2, 5, 6) on real rollout values of a real dataset."""

import gymnasium
import numpy as np
import pytest
import torch

from qmax import data
from qmax.envs import cartpole
from qmax.method import targets
from qmax.method.networks import QNetwork
from qmax.method.rollout import rollout_values
from qmax.models import EquationsModel

CARTPOLE_SHAPE = {
    "state_dim": 4,
    "n_actions": 2,
}  # the paper's network: 4 state variables, 2 actions

MODEL = EquationsModel(cartpole.ENV)

# Start states: near the origin, and one that is one step from falling over.
STARTS = torch.tensor(
    [
        [0.0, 0.0, 0.0, 0.0],
        [0.03, -0.02, 0.01, 0.04],
        [-0.5, 0.3, -0.05, -0.2],
        [1.0, 0.0, 0.2, 0.5],  # theta + 0.02 * 0.5 > 12 degrees: terminal after one step
    ],
    dtype=torch.float64,
)


def always_right(s: torch.Tensor) -> torch.Tensor:
    return torch.ones(s.shape[:-1], dtype=torch.int64)


def pole_only(s: torch.Tensor) -> torch.Tensor:
    return (s[..., 2] + 0.5 * s[..., 3] > 0).long()


def paper_reward(state: np.ndarray) -> float:
    x, _, theta, _ = state
    return (1 - (x / 2.4) ** 2 + 1 - (theta / 0.2095) ** 2) / 2


def gymnasium_return(start: np.ndarray, policy, horizon: int, gamma: float) -> tuple[float, int]:
    """Hand-computed ``sum_k gamma^k r_k`` stepping Gymnasium, up to and including the transition
    into a terminal state; also the number of rewarded steps."""
    env = gymnasium.make("CartPole-v1", max_episode_steps=10_000)
    env.reset(seed=0)
    env.unwrapped.state = np.array(start, dtype=np.float64)
    total, steps = 0.0, 0
    for k in range(horizon):
        state = torch.from_numpy(np.array(env.unwrapped.state, dtype=np.float64))
        _, _, terminated, _, _ = env.step(int(policy(state[None])[0]))
        total += gamma**k * paper_reward(env.unwrapped.state)
        steps += 1
        if terminated:
            break
    env.close()
    return total, steps


@pytest.mark.parametrize("policy", [always_right, pole_only])
@pytest.mark.parametrize(
    ("horizon", "gamma"), [(1, 0.99), (5, 0.99), (60, 0.99), (60, 0.5), (60, 1.0)]
)
def test_rollout_values_match_gymnasium_sums(policy, horizon, gamma):
    values = rollout_values(MODEL, policy, STARTS, horizon, gamma)
    assert values.shape == (len(STARTS),) and values.dtype == torch.float64
    expected = [gymnasium_return(s.numpy(), policy, horizon, gamma)[0] for s in STARTS]
    np.testing.assert_allclose(values.numpy(), expected, rtol=0, atol=1e-10)


def test_always_right_terminates_mid_rollout():
    # Guards the test above: with K = 60, always-right episodes end early (some after 1 step).
    lengths = [gymnasium_return(s.numpy(), always_right, 60, 0.99)[1] for s in STARTS]
    assert max(lengths) < 60 and min(lengths) == 1


def test_horizon_1_is_the_one_step_reward():
    values = rollout_values(MODEL, pole_only, STARTS, 1, 0.99)
    expected = cartpole.reward(cartpole.step(STARTS, pole_only(STARTS)))
    assert torch.equal(values, expected)


def test_termination_is_absorbing():
    s = STARTS[:3]
    lengths = [gymnasium_return(x.numpy(), always_right, 1000, 0.99)[1] for x in s]
    at_end = rollout_values(MODEL, always_right, s, max(lengths), 0.99)
    # Rewards after the terminal transition are 0, however long the horizon.
    assert torch.equal(rollout_values(MODEL, always_right, s, 1000, 0.99), at_end)
    # The terminal transition's own reward counts.
    shorter = rollout_values(MODEL, always_right, s, max(lengths) - 1, 0.99)
    longest = int(np.argmax(lengths))
    assert float(at_end[longest] - shorter[longest]) != 0.0


def test_gamma_weights_the_kth_reward_by_gamma_to_the_k():
    s = STARTS[:2]
    rewards, x = [], s
    for _ in range(4):
        x = cartpole.step(x, pole_only(x))
        rewards.append(cartpole.reward(x))
    gamma = 0.7
    expected = sum(gamma**k * r for k, r in enumerate(rewards))
    torch.testing.assert_close(
        rollout_values(MODEL, pole_only, s, 4, gamma), expected, rtol=0, atol=1e-14
    )
    assert torch.equal(rollout_values(MODEL, pole_only, s, 4, 0.0), rewards[0])


# -- targets -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset() -> data.Transitions:
    return data.collect(cartpole.ENV, 300, 0)


def greedy_values(dataset: data.Transitions, seed: int) -> torch.Tensor:
    """``v = V_MB^pi(s_tp1)`` of a random network's greedy policy (0 on terminal rows)."""
    net = QNetwork((16,), "relu", torch.Generator().manual_seed(seed), **CARTPOLE_SHAPE)
    v = torch.zeros(len(dataset), dtype=torch.float64)
    live = ~dataset.terminal_t
    v[live] = rollout_values(MODEL, net.greedy, dataset.s_tp1[live], 30, 0.99)
    return v


def test_max_targets_never_decrease_and_dominate_baseline(dataset):
    d, gamma = dataset, 0.99
    m, y_prev = None, None
    vs = [greedy_values(d, seed) for seed in range(6)]
    assert any(not torch.equal(a, b) for a, b in zip(vs, vs[1:], strict=False))
    for v in vs:
        y_max, m = targets.max_target(d.r_t, v, m, d.terminal_t, gamma)
        y_base = targets.baseline_target(d.r_t, v, d.terminal_t, gamma)
        assert bool((m >= v).all())
        assert bool((y_max >= y_base).all())
        if y_prev is None:
            assert torch.equal(y_max, y_base)  # m_0 = v_0
        else:
            assert bool((y_max >= y_prev).all())
        y_prev = y_max
    assert bool((y_max > y_base).any())  # the max did something


def test_running_max_does_not_alias_its_inputs():
    v0 = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    m0 = targets.running_max(None, v0)
    v0[0] = 100.0
    assert m0.tolist() == [1.0, 2.0, 3.0]
    m1 = targets.running_max(m0, torch.tensor([0.0, 5.0, 3.0], dtype=torch.float64))
    assert m1.tolist() == [1.0, 5.0, 3.0] and m0.tolist() == [1.0, 2.0, 3.0]


def test_terminal_transitions_get_exactly_the_reward_in_every_mode(dataset):
    d, gamma = dataset, 0.99
    assert int(d.terminal_t.sum()) >= 5
    big = torch.full((len(d),), 1e6, dtype=torch.float64)  # values that must not leak in
    ys = {
        "baseline": targets.baseline_target(d.r_t, big, d.terminal_t, gamma),
        "max": targets.max_target(d.r_t, big, greedy_values(d, 0), d.terminal_t, gamma)[0],
        "fqi": targets.fqi_target(d.r_t, big.float(), d.terminal_t, gamma),
    }
    for mode, y in ys.items():
        assert torch.equal(y[d.terminal_t], d.r_t[d.terminal_t]), mode
        assert bool((y[~d.terminal_t] > 1e5).all()), mode


def test_fqi_target_is_reward_plus_discounted_max_q(dataset):
    d, gamma = dataset, 0.9
    net = QNetwork((16,), "tanh", torch.Generator().manual_seed(0), **CARTPOLE_SHAPE)
    max_q = net.max_q(d.s_tp1)
    y = targets.fqi_target(d.r_t, max_q, d.terminal_t, gamma)
    assert y.dtype == torch.float64
    live = ~d.terminal_t
    expected = d.r_t + gamma * net.q_values(d.s_tp1).max(dim=1).values.double()
    torch.testing.assert_close(y[live], expected[live], rtol=0, atol=1e-12)


def test_baseline_target_is_reward_plus_discounted_value(dataset):
    d, gamma = dataset, 0.99
    v = greedy_values(d, 1)
    y = targets.baseline_target(d.r_t, v, d.terminal_t, gamma)
    live = ~d.terminal_t
    assert torch.equal(y[live], d.r_t[live] + gamma * v[live])
