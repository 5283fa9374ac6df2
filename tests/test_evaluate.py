"""qmax.method.evaluate: success rate and episode lengths on the true cart-pole, checked against Gymnasium."""

import gymnasium
import numpy as np
import pytest
import torch

from qmax.envs import cartpole
from qmax.method.evaluate import evaluate
from qmax.models import EquationsModel

MODEL = EquationsModel(cartpole.ENV)


def linear_controller(s: torch.Tensor) -> torch.Tensor:
    """Push right iff theta + 0.5 theta_dot + 0.05 x + 0.1 x_dot > 0: balances for good."""
    x, x_dot, theta, theta_dot = s.unbind(-1)
    return (theta + 0.5 * theta_dot + 0.05 * x + 0.1 * x_dot > 0).long()


def pole_only_controller(s: torch.Tensor) -> torch.Tensor:
    """Balances the pole but ignores the cart, which drifts off after a few hundred steps."""
    return (s[..., 2] + 0.5 * s[..., 3] > 0).long()


def always_left(s: torch.Tensor) -> torch.Tensor:
    return torch.zeros(s.shape[:-1], dtype=torch.int64)


def random_policy(seed: int):
    g = torch.Generator().manual_seed(seed)
    return lambda s: torch.randint(0, 2, s.shape[:-1], generator=g)


class Counted:
    """A policy wrapper that counts its calls (the evaluator calls the policy once per step)."""

    def __init__(self, policy):
        self.policy, self.calls = policy, 0

    def __call__(self, s):
        self.calls += 1
        return self.policy(s)


def starts(n: int, seed: int = 0) -> torch.Tensor:
    return cartpole.reset_states(n, torch.Generator().manual_seed(seed))


def gymnasium_length(start: np.ndarray, policy, max_steps: int) -> tuple[int, bool]:
    """Episode length and whether it terminated, stepping Gymnasium with ``policy`` itself."""
    env = gymnasium.make("CartPole-v1", max_episode_steps=max_steps)
    env.reset(seed=0)
    env.unwrapped.state = np.array(start, dtype=np.float64)
    for t in range(1, max_steps + 1):
        state = torch.from_numpy(np.array(env.unwrapped.state, dtype=np.float64))
        _, _, terminated, truncated, _ = env.step(int(policy(state[None])[0]))
        if terminated or truncated:
            env.close()
            return t, terminated
    raise AssertionError("Gymnasium's time limit did not end the episode")


def test_random_policy_never_succeeds():
    policy = Counted(random_policy(0))
    res = evaluate(policy, MODEL, starts(200), 5000, success="survive")
    print(f"random policy: mean episode length {res.mean_episode_length:.1f}")
    assert res.success_rate == 0.0
    assert 8 < res.mean_episode_length < 60
    assert res.lengths.shape == (200,) and res.lengths.dtype == torch.int64
    assert bool((res.lengths >= 1).all())
    # Early exit: the loop stops right after the last episode ends, not at step 5000.
    assert policy.calls == int(res.lengths.max())


def test_linear_controller_succeeds():
    res = evaluate(linear_controller, MODEL, starts(100), 5000, success="survive")
    print(f"linear controller: success {res.success_rate}, mean length {res.mean_episode_length}")
    assert res.success_rate >= 0.9
    assert res.mean_episode_length >= 0.9 * 5000


@pytest.mark.parametrize("policy", [always_left, pole_only_controller, linear_controller])
def test_episode_lengths_match_gymnasium(policy):
    steps = 1000
    s0 = starts(6, seed=5)
    res = evaluate(policy, MODEL, s0, steps, success="survive")
    expected = [gymnasium_length(s.numpy(), policy, steps) for s in s0]
    assert res.lengths.tolist() == [length for length, _ in expected]
    assert res.success_rate == pytest.approx(np.mean([not term for _, term in expected]))


def test_pole_only_controller_gives_mixed_outcomes():
    # Guards the Gymnasium comparison above: it covers failures at many different steps.
    res = evaluate(pole_only_controller, MODEL, starts(6, seed=5), 1000, success="survive")
    assert 0.0 < res.success_rate < 1.0
    assert len(set(res.lengths.tolist())) >= 3


def test_success_means_full_length_without_termination():
    s0 = starts(1, seed=2)
    length = int(evaluate(always_left, MODEL, s0, 5000, success="survive").lengths[0])
    assert 5 < length < 20
    ends_on_last_step = evaluate(always_left, MODEL, s0, length, success="survive")
    assert ends_on_last_step.lengths.tolist() == [length]
    assert ends_on_last_step.success_rate == 0.0  # length == steps, but it terminated
    survives = evaluate(always_left, MODEL, s0, length - 1, success="survive")
    assert survives.lengths.tolist() == [length - 1]
    assert survives.success_rate == 1.0


def test_summary_numbers_follow_from_lengths():
    s0 = starts(20, seed=5)
    res = evaluate(pole_only_controller, MODEL, s0, 600, success="survive")
    assert res.mean_episode_length == pytest.approx(float(res.lengths.double().mean()))
    # An episode succeeds over 600 steps iff it is still running after step 600.
    longer = evaluate(pole_only_controller, MODEL, s0, 601, success="survive")
    assert res.success_rate == pytest.approx(float((longer.lengths > 600).double().mean()))
    assert 0.0 < res.success_rate < 1.0
    assert torch.equal(torch.minimum(longer.lengths, torch.tensor(600)), res.lengths)
