"""qmax.loop.reuse: an iteration whose policy is the previous one to the bit, on a deterministic
rollout model, takes over what depends on the policy alone (rollouts, evaluation, model_survival,
the selection's value, the model checks) and gives every number of a full recomputation."""

import tempfile

import pytest
import torch

from conftest import cartpole_loop, typed_config, untimed
from qmax import data, loop
from qmax.envs import cartpole
from qmax.loop import reuse
from qmax.method import backends
from qmax.models import learned

# a learning rate far below float32's resolution: every fit keeps its warm start, so pi_i is the
# same network at every iteration (the fixed point of a run whose targets stopped moving)
FROZEN = ("optimizer.lr=1e-30", "fit.patience=2", "fit.max_epochs=3")
SMALL = ("rollout.horizon=40", "eval.episodes=30", "eval.steps=300", "eval.probe_points=51",
         "iterations=4")  # fmt: skip


@pytest.fixture(scope="module")
def small_data():
    return data.load_or_collect(cartpole.ENV, tempfile.mkdtemp(), 1500, 0)


def counted(monkeypatch, name: str) -> list:
    """Count the calls of ``backends.<name>`` (it still runs)."""
    calls, original = [], getattr(backends, name)

    def wrapper(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(backends, name, wrapper)
    return calls


def assert_same(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        assert untimed(x.metrics) == untimed(y.metrics), x.iteration
        assert all(torch.equal(x.q_state[k], y.q_state[k]) for k in x.q_state)
        assert (x.probe_targets is None) == (y.probe_targets is None)
        if x.probe_targets is not None:
            assert torch.equal(x.probe_targets, y.probe_targets)


def test_policy_digest_and_floor_rule():
    from qmax.method.networks import QNetwork

    a = QNetwork((8,), "relu", torch.Generator().manual_seed(0), state_dim=4, n_actions=2)
    b = QNetwork((8,), "relu", torch.Generator().manual_seed(0), state_dim=4, n_actions=2)
    assert reuse.policy_digest(a) == reuse.policy_digest(b)
    b.flat[3] = torch.nextafter(b.flat[3], torch.tensor(10.0))  # one ulp
    assert reuse.policy_digest(a) != reuse.policy_digest(b)
    lo, hi = torch.tensor([0.0, 1.0]), torch.tensor([0.0, 2.0])
    assert reuse.floor_kept(None, lo) and reuse.floor_kept(lo, hi) and reuse.floor_kept(lo, lo)
    assert not reuse.floor_kept(hi, lo) and not reuse.floor_kept(lo, None)


@pytest.mark.parametrize(
    "mode",
    [
        ("mode=max",),
        ("mode=baseline",),
        ("mode=max", "targets.actions=all"),
        # the decayed running max falls: its floored rollouts are computed again, the rest reused
        ("mode=max", "targets.actions=all", "targets.max=decayed", "targets.decay=0.5"),
        ("mode=fqi",),
    ],
)
def test_a_repeated_policy_reuses_its_rollouts_with_every_number_unchanged(
    small_data, monkeypatch, mode
):
    extra = (*SMALL, *FROZEN, *mode, "eval.survival=true", "eval.select_horizon=60")
    evals = counted(monkeypatch, "evaluate")
    reused = cartpole_loop(small_data, *extra)
    assert len(evals) == 1  # iteration 0 only: the policy never changed
    monkeypatch.setattr(reuse, "policy_digest", lambda net: None)  # never the same
    full = cartpole_loop(small_data, *extra)
    assert len(evals) == 1 + 4
    assert_same(reused, full)
    assert reused[1].metrics["time_eval_s"] < full[1].metrics["time_eval_s"]


def test_a_changing_policy_is_computed_every_iteration(small_data, monkeypatch):
    evals = counted(monkeypatch, "evaluate")
    cartpole_loop(small_data, *SMALL, "mode=max")
    assert len(evals) == 4


def test_a_learned_model_with_draws_never_reuses_and_its_mean_does(small_data, monkeypatch):
    fit = learned.EnsembleSettings(
        members=2, hidden=(32,), activation="silu", lr=3e-3, batch_size=256, max_epochs=3,
        patience=5, val_fraction=0.2, reward="known", termination="known", seed=0,
    )  # fmt: skip
    ens, report, val_idx, _ = learned.fit_ensemble(small_data, fit)

    def model(members_use: str):
        use = learned.UseSettings(members_use, "none", 0.0, 5)
        return learned.LearnedModel(
            ens, use, cartpole.ENV, reward="known", generator=torch.Generator().manual_seed(0),
            report=report, val_idx=val_idx,
        )  # fmt: skip

    assert model("mean").deterministic and not model("random_step").deterministic
    for use, computed in (("mean", 1), ("random_rollout", 3)):  # iterations that compute
        rolls = counted(monkeypatch, "next_state_values")
        settings = loop.Settings.of(typed_config(*SMALL, *FROZEN, "iterations=3", "mode=max"))
        loop.run_loop(small_data, settings, env=cartpole.ENV, model=model(use))
        # per iteration: the data's rows, the probe (max mode) and policy_value_true
        assert len(rolls) == 3 * computed, (use, len(rolls))
        monkeypatch.undo()
