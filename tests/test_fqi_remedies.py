"""The remedies of bootstrapped targets (mode=fqi, the `fqi` config node): each formula on
hand-computed tensors, the CQL term of the fit, the loop's use of them (delayed target network,
clipped double Q, clip, running max), resuming with them, and the config rules."""

import math

import pytest
import torch

from conftest import compose_config, typed_config
from qmax import data, loop
from qmax.envs import cartpole
from qmax.experiment.config import FQI_PLAIN, ConfigError, validate
from qmax.method import targets
from qmax.method.fit import cql_terms, fit, split_indices
from qmax.method.networks import QNetwork, inputs
from qmax.models import EquationsModel

SMALL = (
    "mode=fqi", "fit.patience=5", "fit.max_epochs=30", "rollout.horizon=50", "eval.episodes=50",
    "eval.steps=500", "eval.probe_points=101", "iterations=4",
)  # fmt: skip


# -- the formulas -------------------------------------------------------------------------------
def test_double_q_value_takes_the_min_at_q_a_argmax():
    q_a = torch.tensor([[1.0, 3.0], [5.0, 2.0], [4.0, 4.0]])
    q_b = torch.tensor([[0.0, 2.0], [7.0, 9.0], [1.0, -1.0]])
    # a* = 1, 0, 0 (a tie goes to action 0); min(3, 2), min(5, 7), min(4, 1)
    assert targets.double_q_value(q_a, q_b).tolist() == [2.0, 5.0, 1.0]
    # never above the plain max of Q_A, and equal to it when Q_B = Q_A
    assert targets.double_q_value(q_a, q_a).tolist() == q_a.amax(1).tolist()


@pytest.mark.parametrize(
    ("rewards", "gamma", "bounds"),
    [
        ([0.2, 0.9], 0.9, (0.0, 9.0)),  # positive rewards: 0 is the lower bound (termination)
        ([-1.0, 0.0], 0.99, (-100.0, 0.0)),  # acrobot's and mountain car's rewards
        ([-2.0, 3.0], 0.5, (-4.0, 6.0)),
        ([1.0], 1.0, (-math.inf, math.inf)),  # undiscounted: unbounded
    ],
)
def test_clip_bounds(rewards, gamma, bounds):
    low, high = targets.clip_bounds(torch.tensor(rewards, dtype=torch.float64), gamma)
    assert (low, high) == pytest.approx(bounds)


def test_clip_targets_leaves_terminal_targets_alone():
    y = torch.tensor([-5.0, 50.0, 150.0, 0.5], dtype=torch.float64)
    terminal = torch.tensor([False, False, False, True])
    assert targets.clip_targets(y, terminal, 1.0, 100.0).tolist() == [1.0, 50.0, 100.0, 0.5]


def test_target_network_is_due_every_n_iterations():
    assert [targets.target_network_due(i, 1) for i in range(4)] == [True] * 4
    assert [i for i in range(12) if targets.target_network_due(i, 5)] == [0, 5, 10]


def test_cql_terms_equal_their_definition():
    net = QNetwork((8,), "tanh", torch.Generator().manual_seed(0), state_dim=4, n_actions=2)
    g = torch.Generator().manual_seed(1)
    s = torch.randn(32, 4, generator=g, dtype=torch.float64)
    a = torch.randint(0, 2, (32,), generator=g)
    y = torch.randn(32, generator=g)
    mse, gap = cql_terms(net, net.flat, inputs(s, a), y)
    q = net.q_values(s)  # (32, 2)
    q_logged = q[torch.arange(32), a]
    assert float(mse) == pytest.approx(float((q_logged - y).square().mean()), rel=1e-6)
    expected = torch.log(q.exp().sum(1)) - q_logged  # logsumexp by hand
    assert float(gap) == pytest.approx(float(expected.mean()), rel=1e-5)
    assert float(gap) > 0  # logsumexp_a Q >= max_a Q >= Q(s, a_t)


def test_cql_fit_lowers_the_q_values_of_unseen_actions():
    # Only action 0 appears in the data: the penalty pushes Q(s, 1) below Q(s, 0).
    g = torch.Generator().manual_seed(0)
    s = torch.rand(600, 4, generator=g, dtype=torch.float64) - 0.5
    a = torch.zeros(600, dtype=torch.int64)
    y = (1.0 + s[:, 0]).float()
    x = inputs(s, a)
    tr, va = split_indices(len(x), 0.3, torch.Generator().manual_seed(1))
    gaps = {}
    for alpha in (0.0, 1.0):
        net = QNetwork((16,), "relu", torch.Generator().manual_seed(2), state_dim=4, n_actions=2)
        res = fit(
            net, x[tr], y[tr], x[va], y[va], lr=0.01, betas=(0.9, 0.999), eps=1e-8,
            batch_size=50, patience=20, max_epochs=60, generator=torch.Generator().manual_seed(3),
            backend="torch", cql_alpha=alpha,
        )  # fmt: skip
        q = net.q_values(s)
        gaps[alpha] = float((q[:, 0] - q[:, 1]).mean())
        assert res.val_mse < 0.05  # it still fits the logged action
        assert (res.val_cql_gap is None) == (alpha == 0.0)
    assert gaps[1.0] > gaps[0.0] + 0.5


# -- the loop -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> data.Transitions:
    return data.load_or_collect(cartpole.ENV, tmp_path_factory.mktemp("data"), 1500, 0)


def run(d, *overrides, on_iteration=None, resume=None):
    cfg = typed_config(*SMALL, *overrides)
    model = EquationsModel(cartpole.ENV)
    return loop.run_loop(
        d,
        loop.Settings.of(cfg),
        env=cartpole.ENV,
        model=model,
        on_iteration=on_iteration,
        resume=resume,
    )


def untimed(metrics):
    return {k: v for k, v in metrics.items() if not k.startswith("time_")}


def test_defaults_are_plain_fqi_and_match_the_conf():
    assert {k: getattr(typed_config().fqi, k) for k in FQI_PLAIN} == FQI_PLAIN


def test_delayed_target_network_holds_the_targets(small_data):
    results = run(small_data, "fqi.target_every=3", "iterations=5")
    y = [r.metrics["target_mean"] for r in results]
    probes = [r.probe_targets for r in results]
    # Q^- = Q_0 for iterations 0-2, then Q_3: the targets stay, then move.
    assert y[0] == y[1] == y[2] != y[3]
    assert torch.equal(probes[0], probes[2]) and not torch.equal(probes[2], probes[3])
    assert y[3] == y[4]
    # ... while the policy (Q_i itself, fitted again to the held targets) moves meanwhile.
    assert len({r.metrics["policy_value"] for r in results[:3]}) >= 2


def test_running_max_of_bootstrapped_targets_never_decreases(small_data):
    results = run(small_data, "fqi.running_max=true", "iterations=5")
    for a, b in zip(results, results[1:], strict=False):
        assert b.metrics["target_mean"] >= a.metrics["target_mean"]
        assert bool((b.probe_targets >= a.probe_targets).all())


def test_clip_keeps_every_target_in_the_bounds(small_data):
    low, high = targets.clip_bounds(small_data.r_t, 0.99)
    results = run(small_data, "fqi.clip=true", "rollout.gamma=0.99")
    for r in results:
        assert low <= float(r.probe_targets.min()) and float(r.probe_targets.max()) <= high


def test_double_and_cql_run_and_log_what_they_add(small_data):
    results = run(small_data, "fqi.double=true", "fqi.cql_alpha=0.5", "iterations=3")
    for r in results:
        assert all(math.isfinite(v) for v in r.metrics.values())
        assert r.metrics["fit_val_cql_gap"] > 0
    plain = run(small_data, "iterations=3")
    assert results[1].metrics["target_mean"] != plain[1].metrics["target_mean"]


def test_resume_with_every_remedy_gives_the_uninterrupted_history(small_data):
    overrides = ("fqi.double=true", "fqi.target_every=2", "fqi.running_max=true", "fqi.clip=true")
    full = run(small_data, *overrides)
    states = []
    run(small_data, *overrides, on_iteration=lambda r, s: states.append(s))
    assert states[1].q_b_flat is not None and states[1].boot_b_flat is not None
    resumed = run(small_data, *overrides, resume=states[1])
    for a, b in zip(full[2:], resumed, strict=True):
        assert untimed(a.metrics) == untimed(b.metrics)
        assert torch.equal(a.probe_targets, b.probe_targets)


# -- the config ---------------------------------------------------------------------------------
@pytest.mark.parametrize("override", ["fqi.double=true", "fqi.target_every=5", "fqi.cql_alpha=1"])
def test_remedies_outside_fqi_mode_are_refused_naming_the_key(override):
    with pytest.raises(ConfigError, match=override.split("=")[0] + ".*mode=fqi only"):
        validate(compose_config("mode=max", override))


@pytest.mark.parametrize(
    ("override", "allowed"), [("fqi.target_every=0", ">= 1"), ("fqi.cql_alpha=-1", ">= 0")]
)
def test_remedy_values_out_of_range_are_refused(override, allowed):
    with pytest.raises(ConfigError, match=allowed):
        validate(compose_config("mode=fqi", override))
