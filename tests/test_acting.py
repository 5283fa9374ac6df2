"""The states where the policy acts (``policy.acting_states``): the walk, the one-step
improvement's labels by hand, the option in a real loop (deterministic, exact resume), and its
refusals."""

from __future__ import annotations

import pytest
import torch

from conftest import typed_config
from qmax.envs import GRIDDED, cartpole
from qmax.experiment import config
from qmax.loop import acting
from qmax.method.networks import QNetwork
from qmax.models.equations import EquationsModel

PENDULUM = GRIDDED["pendulum"]


def _net(env, seed: int = 0) -> QNetwork:
    return QNetwork(
        hidden=(16,), activation="tanh", state_dim=env.state_dim, n_actions=len(env.action_names),
        head="action_input", generator=torch.Generator().manual_seed(seed),
    )  # fmt: skip


def test_the_walk_is_the_policys_steps_and_stops_before_a_terminal_state():
    model = EquationsModel(PENDULUM)
    g = torch.Generator().manual_seed(1)
    starts = PENDULUM.reset_states(5, g)
    steps = torch.tensor([0, 1, 3, 7, 2])
    push = lambda s: torch.full((len(s),), 17, dtype=torch.int64)  # noqa: E731
    got = acting.walk(push, model, starts, steps)
    for j in range(5):
        s = starts[j : j + 1]
        for _ in range(int(steps[j])):
            s = model(s, push(s)).s_tp1
        assert torch.equal(got[j], s[0])
    # cart-pole pushed one way falls: a row asked for more steps than it survives stops at its
    # last live state, which is not terminal, and one more push from it terminates
    cp = EquationsModel(cartpole.ENV)
    left = lambda s: torch.zeros(len(s), dtype=torch.int64)  # noqa: E731
    s0 = torch.zeros(2, 4, dtype=torch.float64)
    end = acting.walk(left, cp, s0, torch.tensor([500, 3]))
    assert not cartpole.ENV.terminal(end).any()
    assert bool(cp(end[:1], left(end[:1])).terminal_t[0])
    assert not torch.equal(end[0], end[1])


def test_the_draws_are_distinct_rows_in_range_and_the_same_every_time():
    rows, steps = acting.draws(100, 30, 200, seed=3)
    again = acting.draws(100, 30, 200, seed=3)
    assert torch.equal(rows, again[0]) and torch.equal(steps, again[1])
    assert len(set(rows.tolist())) == 30 and int(rows.max()) < 100
    assert int(steps.min()) >= 0 and int(steps.max()) < 200
    assert len(acting.draws(10, 30, 5, seed=3)[0]) == 10  # M >= N: every row once
    assert not torch.equal(rows, acting.draws(100, 30, 200, seed=4)[0])


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_the_labels_are_the_one_step_improvement_by_hand(backend):
    model = EquationsModel(PENDULUM)
    net = _net(PENDULUM)
    states = PENDULUM.reset_states(8, torch.Generator().manual_seed(2))
    horizon, gamma, a_n = 15, 0.95, len(PENDULUM.action_names)
    labels = acting.improvement_labels(model, net, states, a_n, horizon, gamma, backend)
    for j in range(len(states)):
        q = []
        for a in range(a_n):
            tr = model(states[j : j + 1], torch.tensor([a]))
            v, s, disc = 0.0, tr.s_tp1, 1.0
            for _ in range(horizon):
                b = net.greedy(s)
                step = model(s, b)
                v += disc * float(step.r_t[0])
                disc *= gamma
                s = step.s_tp1
            q.append(float(tr.r_t[0]) + gamma * v)
        best = max(range(a_n), key=lambda a: (q[a], -a))
        assert int(labels[j]) == best, (j, q)


def test_acting_states_of_a_greedy_policy_report_what_changed():
    model = EquationsModel(PENDULUM)
    net = _net(PENDULUM, seed=5)
    s_t = PENDULUM.reset_states(40, torch.Generator().manual_seed(0))
    got = acting.acting_states(model, net, s_t, 12, len(PENDULUM.action_names), 10, 0.9,
                               "numba", seed=0)  # fmt: skip
    rows, steps = acting.draws(40, 12, 10, seed=0)
    assert torch.equal(got.states, acting.walk(net.greedy, model, s_t[rows], steps))
    want = float((got.labels != net.greedy(got.states)).double().mean())
    assert got.changed == want and 0 <= want <= 1


SMALL = (
    "env=pendulum", "mode=max", "targets.actions=all", "policy.distill=true", "fit.patience=3",
    "fit.max_epochs=20", "rollout.horizon=20", "eval.episodes=10", "eval.steps=60",
    "eval.probe_points=11", "iterations=4", "policy.patience=3", "policy.acting_states=50",
)  # fmt: skip


LEARNED = ("dynamics=learned", "dynamics.max_epochs=5", "dynamics.members=2",
           "dynamics.angles=sincos")  # fmt: skip


@pytest.mark.parametrize(
    ("actor", "dynamics"),
    [(False, ()), (True, ()), (True, LEARNED)],
    ids=["grid", "actor", "learned"],
)
def test_a_run_with_acting_states_is_deterministic_and_resumes_exactly(tmp_path, actor, dynamics):
    """Twice and resumed from its state after iteration 1: the same numbers and checkpoints, to
    the bit (the acting states' draws are the same every iteration, so nothing of them travels
    in the resume state; on a learned model their rollouts draw from its stream, which does),
    on the equations and on a learned model; and the states change the policy's fit."""
    from conftest import same_and_resumed, untimed
    from qmax import data, loop
    from qmax.models import builders

    d = data.load_or_collect(PENDULUM, tmp_path, 600, 0)
    actor_args = ("policy.actor=true",) if actor else ()
    cfg = typed_config(*SMALL, *actor_args, *dynamics)

    def run(cfg=cfg, on_iteration=None, resume=None):
        s = loop.Settings.of(cfg)
        model = builders.build(cfg.dynamics, PENDULUM, d, str(tmp_path / "models"), cfg.seed)
        return loop.run_loop(d, s, env=PENDULUM, model=model, on_iteration=on_iteration,
                             resume=resume)  # fmt: skip

    full = same_and_resumed(run)
    assert all("acting_changed" in r.metrics for r in full[:-1])
    assert "acting_changed" not in full[-1].metrics  # no fit after the last iteration
    without = run(cfg=typed_config(*SMALL[:-1], *actor_args, *dynamics))
    pi_0 = {k: v for k, v in untimed(full[0].metrics).items() if k != "acting_changed"}
    assert untimed(without[0].metrics) == pi_0  # pi_0 is fitted before any acting state
    assert any(
        not torch.equal(a.q_state[k], b.q_state[k])
        for a, b in zip(full[1:], without[1:], strict=True) for k in a.q_state
    )  # fmt: skip


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("env=pendulum", "policy.acting_states=100"),
         "policy.acting_states is invalid without policy.distill=true"),
        (("env=pendulum", "experiment=offline", "policy.acting_states=0"),
         "policy.acting_states"),
    ],
)  # fmt: skip
def test_invalid_acting_states_are_refused_before_any_work(overrides, message):
    with pytest.raises(config.ConfigError, match=message):
        typed_config(*overrides)


def test_unset_acting_states_keep_the_run_identity():
    from conftest import compose_config
    from qmax.experiment import identity

    def key(*overrides):
        return identity.run_key(config.as_plain(compose_config(*overrides)), version="v")

    base = ("env=pendulum", "experiment=offline")
    assert key(*base) != key(*base, "policy.acting_states=100")
    assert "policy.acting_states" not in config.params(config.as_plain(compose_config(*base)))
