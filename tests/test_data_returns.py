"""targets.data_returns: the data's own logged returns as one more lower bound in max mode's
point-wise max (qmax.method.targets.logged_returns), exact where the episode is seen to its
end or for K steps, bounded below by the worst tail where it was cut."""

import math
import tempfile

import pytest
import torch

from conftest import cartpole_loop, typed_config
from qmax import data
from qmax.envs import acrobot, cartpole
from qmax.experiment.config import ConfigError
from qmax.method import targets

T, F = True, False


def test_logged_returns_exact_cut_and_unknown():
    # episode A: rows 0-2, ends terminal; episode B: rows 3-6, cut (no terminal)
    r = torch.tensor([1.0, 2.0, 4.0, -1.0, -1.0, -1.0, -1.0], dtype=torch.float64)
    term = torch.tensor([F, F, T, F, F, F, F])
    start = torch.tensor([T, F, F, T, F, F, F])
    g = targets.logged_returns(r, term, start, horizon=3, gamma=0.5, r_low=-1.0)
    assert g[0] == 2.0 + 0.5 * 4.0  # terminal within K: exact, nothing after the terminal
    assert g[1] == 4.0
    assert g[2] == -math.inf  # a terminal row: no next state to bound
    assert g[3] == -1.0 - 0.5 - 0.25  # K = 3 logged steps: the exact 3-step return
    assert g[4] == -1.0 - 0.5 + 0.25 * -1.0  # 2 seen, 1 unseen at the worst reward
    assert g[5] == -1.0 + 0.5 * -1.0 + 0.25 * -1.0
    assert g[6] == -math.inf  # the cut episode's last row: nothing logged after it
    # positive rewards: the worst tail of a cut episode is termination (0), not r_low
    pos = targets.logged_returns(r.abs(), term, start, horizon=3, gamma=0.5, r_low=1.0)
    assert pos[4] == 1.0 + 0.5 * 1.0


def test_a_logged_return_never_exceeds_the_optimal_value_of_its_data(tmp_path):
    """On acrobot's random data with the true equations: each bound is a realised return of the
    logged actions, which the equations replay exactly (deterministic)."""
    d = data.load_or_collect(acrobot.ENV, tmp_path, 3000, 0)
    g = targets.logged_returns(
        d.r_t, d.terminal_t, data.episode_starts(d), 50, 0.99, float(d.r_t.min())
    )
    finite = torch.isfinite(g)
    assert float(finite.double().mean()) > 0.9
    # replay the logged actions from s_tp1 on the equations for the rows with 50 steps logged
    rows = torch.nonzero(finite).flatten()[:200]
    replayed = torch.zeros(len(rows), dtype=torch.float64)
    for j, t in enumerate(rows.tolist()):
        s, disc = d.s_tp1[t : t + 1], 1.0
        for k in range(50):
            u = t + 1 + k
            if u >= len(d) or not torch.equal(d.s_t[u : u + 1], s):
                replayed[j] += disc * -1.0 * (0.99**0 - 0.99 ** (50 - k)) / (1 - 0.99)
                break
            s2 = acrobot.ENV.step(s, d.a_t[u : u + 1])
            replayed[j] += disc * float(acrobot.ENV.reward(s, d.a_t[u : u + 1], s2))
            disc *= 0.99
            if bool(acrobot.ENV.terminal(s2)):
                break
            s = s2
    assert torch.allclose(replayed, g[rows], atol=1e-9)


@pytest.fixture(scope="module")
def small_data():
    return data.load_or_collect(cartpole.ENV, tempfile.mkdtemp(), 1500, 0)


@pytest.mark.parametrize("actions", ["data", "all"])
def test_max_mode_with_data_returns_keeps_them_in_its_running_max(small_data, actions):
    extra = ("rollout.horizon=40", "eval.episodes=20", "eval.steps=200", "eval.probe_points=51",
             "iterations=3", "mode=max", f"targets.actions={actions}")  # fmt: skip
    plain = cartpole_loop(small_data, *extra)
    joined = cartpole_loop(small_data, *extra, "targets.data_returns=true")
    for a, b in zip(plain, joined, strict=True):
        assert 0.0 <= b.metrics["data_return_active"] <= 1.0
        assert "data_return_active" not in a.metrics
    # the same Q_0 and pi_0: the same rollouts, and targets at least as high with the data's
    assert joined[0].metrics["policy_value"] == plain[0].metrics["policy_value"]
    assert joined[0].metrics["target_mean"] > plain[0].metrics["target_mean"]
    assert joined[0].metrics["data_return_active"] > 0.0


def test_data_returns_need_max_modes_pointwise_rule():
    for bad in (("mode=baseline",), ("mode=max", "targets.max=window")):
        with pytest.raises(ConfigError, match="targets.data_returns=true is invalid"):
            typed_config(*bad, "targets.data_returns=true")
    assert typed_config("mode=max", "targets.data_returns=true").targets.data_returns


def test_a_cloned_policy_joins_the_running_max(small_data):
    """targets.cloned_policy: a classifier fitted to the logged actions, rolled out once; its
    values lift iteration 0's targets (the same Q_0: the run's own stream is not drawn from)."""
    extra = ("rollout.horizon=40", "eval.episodes=20", "eval.steps=200", "eval.probe_points=51",
             "iterations=2", "mode=max")  # fmt: skip
    plain = cartpole_loop(small_data, *extra)
    cloned = cartpole_loop(small_data, *extra, "targets.cloned_policy=true")
    assert cloned[0].metrics["policy_value"] == plain[0].metrics["policy_value"]
    assert all(torch.equal(cloned[0].q_state[k], plain[0].q_state[k]) for k in plain[0].q_state)
    assert cloned[0].metrics["target_mean"] >= plain[0].metrics["target_mean"]
    assert math.isfinite(cloned[0].metrics["cloned_policy_value"])
    assert "cloned_policy_value" not in cloned[1].metrics
    both = cartpole_loop(
        small_data, *extra, "targets.cloned_policy=true", "targets.data_returns=true"
    )
    assert both[0].metrics["target_mean"] >= cloned[0].metrics["target_mean"]
    with pytest.raises(ConfigError, match="targets.cloned_policy=true is invalid"):
        typed_config("mode=fqi", "targets.cloned_policy=true")


def test_random_rollouts_join_the_running_max(small_data):
    """targets.random_rollouts: uniformly random actions rolled out once from every fitted row,
    from their own stream: iteration 0's policy and Q_0 are the plain run's, its targets at least
    as high; the same seed gives the same numbers. Each value is a realised return of the
    candidates it drew, which the equations replay (checked by hand on the first rows)."""
    from qmax.method.rollout import UniformPolicy, rollout_values
    from qmax.models.equations import EquationsModel

    extra = ("rollout.horizon=40", "eval.episodes=20", "eval.steps=200", "eval.probe_points=51",
             "iterations=2", "mode=max")  # fmt: skip
    plain = cartpole_loop(small_data, *extra)
    rand = cartpole_loop(small_data, *extra, "targets.random_rollouts=true")
    again = cartpole_loop(small_data, *extra, "targets.random_rollouts=true")
    assert rand[0].metrics["policy_value"] == plain[0].metrics["policy_value"]
    assert all(torch.equal(rand[0].q_state[k], plain[0].q_state[k]) for k in plain[0].q_state)
    assert rand[0].metrics["target_mean"] > plain[0].metrics["target_mean"]
    value = rand[0].metrics["random_policy_value"]
    assert math.isfinite(value) and value < plain[0].metrics["policy_value"]  # random: worse
    assert "random_policy_value" not in rand[1].metrics
    assert rand[1].metrics["target_mean"] == again[1].metrics["target_mean"]
    # the policy: fresh draws each call from its stream, every action in range
    env = cartpole.ENV
    s0 = small_data.s_t[:50]
    a = UniformPolicy(2, torch.Generator().manual_seed(3)).greedy(s0)
    assert a.dtype == torch.int64 and set(a.tolist()) == {0, 1}
    v = rollout_values(EquationsModel(env), UniformPolicy(2, torch.Generator().manual_seed(3)).greedy,
                       s0, 30, 0.9)  # fmt: skip
    g = torch.Generator().manual_seed(3)  # by hand: the same draws, live rows in order
    s, alive, disc, want = s0, torch.arange(50), 1.0, torch.zeros(50, dtype=torch.float64)
    for _ in range(30):
        if alive.numel() == 0:
            break
        act = torch.randint(2, (alive.numel(),), generator=g)
        s2 = env.step(s, act)
        want[alive] += disc * env.reward(s, act, s2)
        keep = ~env.terminal(s2)
        alive, s, disc = alive[keep], s2[keep], disc * 0.9
    assert torch.allclose(v, want, rtol=0, atol=1e-12)
    with pytest.raises(ConfigError, match="targets.random_rollouts=true is invalid"):
        typed_config("mode=baseline", "targets.random_rollouts=true")
