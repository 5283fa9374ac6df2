"""Issue 25, targets a policy can earn: max mode's rules (``targets.max``: window, decayed,
best_policy), the distilled greedy policy (``policy.distill``) and the selection horizon
(``eval.select_horizon``). Each is off by default; each is checked by hand on tiny tensors and in
the real loop on real cart-pole data, composed by Hydra from conf/."""

import math
from pathlib import Path

import pytest
import torch

import qmax
from conftest import compose_config, typed_config, untimed
from qmax import data, loop
from qmax.data import episode_starts
from qmax.envs import cartpole
from qmax.experiment import config, identity
from qmax.loop import modes
from qmax.loop.rows import probe_transitions
from qmax.method import backends, distill, targets
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel

SMALL = (
    "fit.patience=5", "fit.max_epochs=30", "rollout.horizon=50", "eval.episodes=30",
    "eval.steps=300", "eval.probe_points=51", "iterations=4", "policy.patience=3",
)  # fmt: skip
MODEL = EquationsModel(cartpole.ENV)


@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> data.Transitions:
    return data.load_or_collect(cartpole.ENV, tmp_path_factory.mktemp("data"), 1500, 0)


def run(d, *overrides, on_iteration=None, resume=None):
    cfg = typed_config(*SMALL, *overrides)
    return loop.run_loop(
        d, loop.Settings.of(cfg), env=cartpole.ENV, model=MODEL, on_iteration=on_iteration,
        resume=resume,
    )  # fmt: skip


def assert_same(a: list, b: list) -> None:
    assert [r.iteration for r in a] == [r.iteration for r in b]
    for x, y in zip(a, b, strict=True):
        assert untimed(x.metrics) == untimed(y.metrics)
        assert all(torch.equal(x.q_state[k], y.q_state[k]) for k in x.q_state)
        assert torch.equal(x.probe_targets, y.probe_targets)


def network_of(state: dict) -> QNetwork:
    """A checkpoint (``IterationResult.q_state``) as a network of the small runs' shape."""
    net = QNetwork((64,), "relu", torch.Generator(), state_dim=4, n_actions=2)
    net.load_state_dict(state)
    return net


# -- the rules on tiny tensors ---------------------------------------------------------------------
def test_window_max_keeps_the_last_n_values_by_hand():
    vs = [torch.tensor([1.0, 5.0]), torch.tensor([3.0, 2.0]), torch.tensor([2.0, 1.0])]
    kept, ms = None, []
    for v in vs:
        m, kept = targets.window_max(kept, v, 2)
        ms.append(m.tolist())
    assert ms == [[1.0, 5.0], [3.0, 5.0], [3.0, 2.0]]  # the 5.0 of iteration 0 expires at 2
    assert kept.shape == (2, 2)
    m, kept = targets.window_max(None, vs[0], 1)
    assert torch.equal(targets.window_max(kept, vs[1], 1)[0], vs[1])  # n = 1: baseline's values
    with pytest.raises(ValueError, match="window"):
        targets.window_max(None, vs[0], 0)


def test_decayed_max_shrinks_the_excess_by_hand():
    m_prev, v = torch.tensor([10.0, 1.0]), torch.tensor([6.0, 4.0])
    # excess 4 kept at a quarter: 6 + 1; below v: v itself
    assert targets.decayed_max(m_prev, v, 0.25).tolist() == [7.0, 4.0]
    assert targets.decayed_max(m_prev, v, 0.0).tolist() == v.tolist()  # baseline's values
    assert torch.equal(targets.decayed_max(None, v, 0.5), v)
    with pytest.raises(ValueError, match="decay"):
        targets.decayed_max(m_prev, v, 1.0)


def test_best_policy_values_by_hand():
    best, v = torch.tensor([1.0, 2.0]), torch.tensor([0.5, 3.0])
    assert targets.best_policy_values(best, v, improved=False) is best
    assert torch.equal(targets.best_policy_values(best, v, improved=True), v)
    assert torch.equal(targets.best_policy_values(None, v, improved=False), v)


def test_the_rules_are_max_modes_entry_with_their_targets():
    rule = loop.settings.MaxRuleSettings("window", 3, 0.0)
    entry = modes.get("max", rule)
    assert entry.takes_improved and entry.floor is modes.no_floor and entry.probe_every_iteration
    plain = loop.settings.MaxRuleSettings("pointwise", 3, 0.0)
    assert modes.get("max", plain) is modes.MODES["max"]  # the paper's entry itself
    with pytest.raises(ValueError, match="mode=max only"):
        modes.get("baseline", rule)


# -- the rules in the loop -------------------------------------------------------------------------
@pytest.mark.parametrize("actions", ["data", "all"])
def test_a_window_as_long_as_the_run_is_the_papers_max_bit_for_bit(small_data, actions):
    """No value expires: the same targets, policies, probe and metrics (the window's rollouts
    compute every row's value, the paper's stop the rows below the running max: the max is the
    same either way)."""
    paper = run(small_data, "mode=max", f"targets.actions={actions}")
    window = run(small_data, "mode=max", f"targets.actions={actions}", "targets.max=window",
                 "targets.window=4")  # fmt: skip
    assert_same(paper, window)
    longer = run(small_data, "mode=max", f"targets.actions={actions}", "targets.max=window",
                 "targets.window=50")  # fmt: skip
    assert_same(paper, longer)


def test_a_short_window_lets_old_values_expire(small_data):
    paper = run(small_data, "mode=max", "iterations=5")
    short = run(small_data, "mode=max", "iterations=5", "targets.max=window", "targets.window=1")
    base = run(small_data, "mode=baseline", "iterations=5")
    # n = 1 is the baseline's targets: every number the same (the probe: where both have it)
    for a, b in zip(short, base, strict=True):
        assert {k: v for k, v in untimed(a.metrics).items()} == untimed(b.metrics)
    assert [r.metrics["target_mean"] for r in short] != [r.metrics["target_mean"] for r in paper]


def test_best_policy_targets_are_the_selected_past_policys_rollout_values(small_data):
    """At every iteration the targets are r + gamma V^{pi_b} with b the highest policy value so
    far (ties to the earliest): on the data, target_mean is b's policy value exactly; on the
    probe, the targets recomputed from b's checkpoint."""
    results = run(small_data, "mode=max", "targets.max=best_policy", "iterations=6")
    values = [r.metrics["policy_value"] for r in results]
    probe = probe_transitions(MODEL, cartpole.ENV.probe.states(51), 2)
    switched = False
    for i, r in enumerate(results):
        b = max(range(i + 1), key=lambda j: (values[j], -j))
        switched |= b != i
        assert r.metrics["target_mean"] == values[b]
        v = backends.next_state_values(MODEL, network_of(results[b].q_state), probe, 50, 0.99,
                                       "numba")  # fmt: skip
        y = targets.baseline_target(probe.r_t, v, probe.terminal_t, 0.99)
        assert torch.equal(r.probe_targets, y.view(2, -1))
    assert switched, "no iteration kept an earlier policy: the test shows nothing"
    ys = [r.metrics["target_mean"] for r in results]
    assert all(b >= a for a, b in zip(ys, ys[1:], strict=False))  # monotone by construction


def test_decayed_targets_lie_between_the_policys_value_and_the_papers(small_data):
    results = run(small_data, "mode=max", "targets.max=decayed", "targets.decay=0.5",
                  "targets.actions=all")  # fmt: skip
    for r in results:
        # m_i >= v_i on every row: the logged rows' targets are at least the policy value
        assert r.metrics["target_mean_logged"] >= r.metrics["policy_value"] - 1e-9
    base = run(small_data, "mode=max", "targets.max=decayed", "targets.decay=0.0")
    ref = run(small_data, "mode=baseline")
    for a, b in zip(base, ref, strict=True):
        assert untimed(a.metrics) == untimed(b.metrics)  # decay 0: the baseline's targets


@pytest.mark.parametrize(
    "overrides",
    [
        ("targets.max=window", "targets.window=2"),
        ("targets.max=best_policy",),
        ("targets.max=decayed",),
        ("targets.actions=all", "policy.distill=true", "eval.select_horizon=120"),
        ("targets.actions=all", "policy.distill=true", "network.average=2",
         "network.head=per_action", "targets.max=best_policy"),
    ],
)  # fmt: skip
def test_same_config_same_numbers_and_resume_is_exact(small_data, overrides):
    full = run(small_data, "mode=max", *overrides)
    states = []
    again = run(small_data, "mode=max", *overrides, on_iteration=lambda r, s: states.append(s))
    assert_same(full, again)
    resumed = run(small_data, "mode=max", *overrides, resume=states[1])
    assert_same(full[2:], resumed)


# -- the distilled policy --------------------------------------------------------------------------
@pytest.mark.parametrize("head", ["action_input", "per_action"])
def test_the_cross_entropy_gradient_is_autograds(head):
    net = QNetwork((8,), "relu", torch.Generator().manual_seed(1), state_dim=4, n_actions=3,
                   head=head)  # fmt: skip
    x = torch.randn(3, 7, 5, generator=torch.Generator().manual_seed(2))
    x[:, :, 4] = torch.arange(3.0).unsqueeze(1)  # the action input of each action's rows
    labels = torch.tensor([0, 1, 2, 0, 1, 2, 2])
    grad = torch.zeros_like(net.flat)
    distill.gradient(net, x, labels, *net.views(grad))
    p = net.flat.detach().clone().requires_grad_(True)
    ref = torch.autograd.grad(distill.cross_entropy(net, p, x, labels), p)[0]
    torch.testing.assert_close(grad, ref, rtol=1e-5, atol=1e-6)
    # the loss by hand: logsumexp - the label's logit
    z = distill.logits(net, net.flat, x)
    by_hand = sum(math.log(z[t].exp().sum()) - z[t, labels[t]] for t in range(7)) / 7
    assert float(distill.cross_entropy(net, net.flat, x, labels)) == pytest.approx(float(by_hand))


def test_best_actions_are_the_targets_argmax_ties_to_the_lowest():
    y = torch.tensor([1.0, 5.0, 2.0, 3.0, 5.0, 1.0])  # action-major: A = 2, N = 3
    assert distill.best_actions(y, 2).tolist() == [1, 0, 0]


def test_the_distilled_policy_acts_evaluates_and_is_exported(small_data):
    results = run(small_data, "mode=max", "targets.actions=all", "policy.distill=true")
    ev = typed_config(*SMALL).eval
    starts = cartpole.ENV.reset_states(ev.episodes, torch.Generator().manual_seed(ev.seed))
    for r in results:
        m = r.metrics
        assert 0 <= m["policy_target_agreement"] <= 1 and m["distill_val_loss"] > 0
        assert {"target_greedy_agreement", "distill_epochs", "time_distill_s"} <= m.keys()
        # the checkpoint is the acting classifier: its evaluation is the logged success rate,
        # through the compiled kernels (a one-hidden-layer network of Q's shape)
        pi = network_of(r.q_state)
        assert backends.compiled_episodes(pi, MODEL, "numba")
        assert (
            backends.evaluate(cartpole.ENV, pi, starts, ev.steps, "numba").success_rate
            == (m["success_rate"])
        )
        # and its rollouts give the logged policy value
        pv = backends.policy_value(MODEL, pi, small_data, 50, 0.99, "numba")
        assert pv == m["policy_value"]
    # the classifier follows the targets' best action more often than Q's greedy choice does
    late = results[1:]
    assert sum(r.metrics["policy_target_agreement"] for r in late) > sum(
        r.metrics["target_greedy_agreement"] for r in late
    )
    # the torch path computes the same classifier's episodes (the rule routes, it does not decide)
    pi = network_of(results[-1].q_state)
    assert (
        backends.evaluate(cartpole.ENV, pi, starts, ev.steps, "torch").success_rate
        == (results[-1].metrics["success_rate"])
    )


# -- the selection horizon -------------------------------------------------------------------------
def test_policy_value_select_is_the_episode_starts_value_at_its_horizon(small_data):
    results = run(small_data, "mode=max", "eval.select_horizon=200")
    starts = small_data.s_t[episode_starts(small_data)]
    for r in results:
        v = backends.rollout_values(MODEL, network_of(r.q_state), starts, 200, 0.99, "numba")
        assert r.metrics["policy_value_select"] == float(v.mean())
    assert "policy_value_select" not in run(small_data, "mode=max", "iterations=1")[0].metrics
    # undiscounted (eval.select_gamma=1): the reward summed until failure or the horizon
    (r,) = run(small_data, "mode=max", "iterations=1", "eval.select_horizon=200",
               "eval.select_gamma=1.0")  # fmt: skip
    v = backends.rollout_values(MODEL, network_of(r.q_state), starts, 200, 1.0, "numba")
    assert r.metrics["policy_value_select"] == float(v.mean())
    lengths, _ = backends.episodes(MODEL, network_of(r.q_state), starts, 200, "numba")
    assert float(v.max()) <= float(lengths.max())  # rewards are at most 1 per step


# -- the config ------------------------------------------------------------------------------------
def test_each_option_is_off_by_default_and_composes():
    c = typed_config()
    assert (str(c.targets.max), c.policy.distill, c.eval.select_horizon) == (
        "pointwise",
        False,
        None,
    )
    c = typed_config("targets.max=window", "targets.window=7", "policy.distill=true",
                     "targets.actions=all", "eval.select_horizon=5000")  # fmt: skip
    s = loop.Settings.of(c)
    assert s.max_rule == loop.settings.MaxRuleSettings("window", 7, c.targets.decay)
    assert s.policy.distill and s.eval.select_horizon == 5000


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ("mode=baseline", "targets.max=window"),
            "targets.max=window is invalid with mode=baseline",
        ),
        (
            ("targets.max=best_policy", "mode=fqi"),
            "targets.max=best_policy is invalid with mode=fqi",
        ),
        (("targets.window=0",), "targets.window=0 is invalid"),
        (("targets.decay=1.0",), r"targets.decay=1.0 is invalid: must be a number in \[0, 1\)"),
        (("policy.distill=true",), "policy.distill=true is invalid with targets.actions=data"),
        (("policy.distill=true", "targets.actions=all", "mode=fqi"), "invalid with mode=fqi"),
        (("policy.patience=0",), "policy.patience=0 is invalid"),
        (("eval.select_horizon=0",), "eval.select_horizon=0 is invalid"),
        (("eval.select_gamma=0",), "eval.select_gamma=0.0 is invalid"),
    ],
)
def test_invalid_options_are_refused_before_any_work(overrides, message):
    with pytest.raises(config.ConfigError, match=message):
        typed_config(*overrides)
    with pytest.raises(Exception, match="Error"):  # Hydra's schema: an unknown rule
        compose_config("targets.max=nope")


def test_the_options_are_part_of_the_run_identity():
    def key(*overrides):
        return identity.run_key(config.as_plain(compose_config(*overrides)), version="v")

    keys = {
        key(), key("targets.max=window"), key("targets.max=window", "targets.window=3"),
        key("targets.max=decayed"), key("targets.max=best_policy"),
        key("targets.actions=all"), key("targets.actions=all", "policy.distill=true"),
        key("eval.select_horizon=5000"), key("eval.select_horizon=5000", "eval.select_gamma=1"),
    }  # fmt: skip
    assert len(keys) == 9
    assert key("tracking.experiment=elsewhere") == key()  # where results go is not identity
    assert "distill.py" in {p.name for p in identity.hashed_files(Path(qmax.__file__).parent)}
