"""qmax.cartpole against Gymnasium's CartPole-v1: dynamics, termination, reward, reset."""

import gymnasium
import numpy as np
import pytest
import torch

from qmax.envs import cartpole
from qmax.models import EquationsModel

# Ranges that cover and exceed the termination bounds (|x| > 2.4, |theta| > 0.2094).
LOW = np.array([-3.0, -3.0, -0.3, -3.0])
HIGH = np.array([3.0, 3.0, 0.3, 3.0])


def gym_step_from(env, state: np.ndarray, action: int):
    """Gymnasium's step from an arbitrary float64 state: (next state, reward, terminated)."""
    env.unwrapped.state = np.array(state, dtype=np.float64)
    env.unwrapped.steps_beyond_terminated = None  # each state is a fresh "first" step
    _, reward, terminated, _, _ = env.step(action)
    return np.array(env.unwrapped.state, dtype=np.float64), reward, terminated


def test_step_and_terminal_match_gymnasium_on_10000_random_states():
    rng = np.random.default_rng(0)
    states = rng.uniform(LOW, HIGH, size=(10_000, 4))
    env = gymnasium.make("CartPole-v1")
    env.reset(seed=0)
    for action in (0, 1):
        gym_next = np.empty_like(states)
        gym_term = np.empty(len(states), dtype=bool)
        for i, s in enumerate(states):
            gym_next[i], reward, gym_term[i] = gym_step_from(env, s, action)
            assert reward == 1.0  # Gymnasium's own reward (not ours): 1 on every first step
        s_t = torch.from_numpy(states)
        ours = cartpole.step(s_t, torch.full((len(states),), action))
        max_diff = float(np.abs(ours.numpy() - gym_next).max())
        print(f"action {action}: max |ours - gymnasium| = {max_diff:.3e}")
        assert max_diff <= 1e-12
        np.testing.assert_array_equal(cartpole.terminal(ours).numpy(), gym_term)
        # The sample is informative: both outcomes occur often.
        assert 0.2 < gym_term.mean() < 0.8
    env.close()


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_batched_model_replays_gymnasium_episodes(seed):
    n_envs = 4
    envs = [gymnasium.make("CartPole-v1") for _ in range(n_envs)]
    for k, env in enumerate(envs):
        env.reset(seed=100 * seed + k)
    s = torch.from_numpy(np.stack([env.unwrapped.state for env in envs]))
    alive = np.ones(n_envs, dtype=bool)
    rng = np.random.default_rng(seed)
    model = EquationsModel(cartpole.ENV)
    steps = 0
    while alive.any():
        actions = rng.integers(0, 2, size=n_envs)
        tr = model(s, torch.from_numpy(actions))
        for k in np.flatnonzero(alive):
            _, _, terminated, truncated, _ = envs[k].step(int(actions[k]))
            np.testing.assert_allclose(
                tr.s_tp1[k].numpy(), envs[k].unwrapped.state, rtol=0, atol=1e-12
            )
            assert bool(tr.terminal_t[k]) == terminated
            assert not truncated
            alive[k] = not terminated
        assert torch.equal(tr.r_t, cartpole.reward(tr.s_tp1))
        s = tr.s_tp1
        steps += 1
    assert steps > 5  # random episodes last ~10-50 steps


def test_step_is_batched_over_leading_dimensions():
    g = torch.Generator().manual_seed(0)
    s = (torch.rand((3, 5, 4), generator=g, dtype=torch.float64) - 0.5) * 2
    a = torch.randint(0, 2, (3, 5), generator=g)
    flat = cartpole.step(s.reshape(-1, 4), a.reshape(-1))
    assert torch.equal(cartpole.step(s, a).reshape(-1, 4), flat)
    assert torch.equal(cartpole.step(s, a.bool()), cartpole.step(s, a))


@pytest.mark.parametrize(
    ("state", "expected"),
    [
        ((0.0, 0.0, 0.0, 0.0), 1.0),
        ((0.0, 5.0, 0.0, -7.0), 1.0),  # velocities do not enter the reward
        ((2.4, 0.0, 0.0, 0.0), 0.5),
        ((-2.4, 0.0, 0.0, 0.0), 0.5),
        ((0.0, 0.0, 0.2095, 0.0), 0.5),
        ((0.0, 0.0, -0.2095, 0.0), 0.5),
        ((2.4, 0.0, 0.2095, 0.0), 0.0),
        ((1.2, 0.0, 0.0, 0.0), (2 - 0.25) / 2),
        ((-1.2, 1.0, 0.1, 2.0), (2 - 0.25 - (0.1 / 0.2095) ** 2) / 2),
        ((4.8, 0.0, 0.0, 0.0), (2 - 4) / 2),  # beyond the bounds it goes negative
    ],
)
def test_reward_hand_values(state, expected):
    r = cartpole.reward(torch.tensor(state, dtype=torch.float64))
    assert r.shape == ()
    assert float(r) == pytest.approx(expected, abs=1e-15)


def test_reward_is_batched():
    s = torch.zeros(2, 3, 4, dtype=torch.float64)
    s[1, :, 0] = 2.4
    assert torch.equal(
        cartpole.reward(s), torch.tensor([[1.0] * 3, [0.5] * 3], dtype=torch.float64)
    )


def test_terminal_bounds_are_strict():
    th = 12 * 2 * np.pi / 360
    eps = 1e-9
    cases = {
        (2.4, 0, 0, 0): False,
        (2.4 + eps, 0, 0, 0): True,
        (-2.4 - eps, 0, 0, 0): True,
        (0, 0, th, 0): False,
        (0, 0, th + eps, 0): True,
        (0, 0, -th - eps, 0): True,
        (0, 100.0, 0, -100.0): False,  # velocities never terminate
        (0, 0, 0.2095, 0): True,  # the reward's scale lies just beyond 12 degrees
    }
    s = torch.tensor(list(cases), dtype=torch.float64)
    assert cartpole.terminal(s).tolist() == list(cases.values())


def test_reset_states_in_bounds_and_seeded():
    s = cartpole.reset_states(5000, torch.Generator().manual_seed(3))
    assert s.shape == (5000, 4) and s.dtype == torch.float64
    assert bool((s.abs() < 0.05).all())
    assert float(s.abs().max()) > 0.049  # the whole interval is used
    assert abs(float(s.mean())) < 0.002
    again = cartpole.reset_states(5000, torch.Generator().manual_seed(3))
    other = cartpole.reset_states(5000, torch.Generator().manual_seed(4))
    assert torch.equal(s, again)
    assert not torch.equal(s, other)
