"""The distilled policy as a deterministic actor (``policy.actor``, :mod:`qmax.method.actor`): the
grid view's box action at a real candidate index, the actor's fit, its place in the backends'
rule, the config's refusals, and a real pendulum run whose exported controller (TorchScript and
ONNX) emits the actor's box action in Gymnasium."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
import torch

from conftest import typed_config
from qmax.envs import GRIDDED
from qmax.envs.grid import at_index
from qmax.experiment import config
from qmax.method import backends
from qmax.method.actor import HALF_KEY, Actor, fit_actor, from_state
from qmax.method.distill import DistillResult
from qmax.method.networks import state_layers
from qmax.models.equations import EquationsModel
from small_runs import small_run

PENDULUM = GRIDDED["pendulum"]


def test_a_whole_index_is_the_candidate_and_a_real_one_lies_between():
    table = torch.tensor(PENDULUM.action_values, dtype=torch.float64)
    t = table.tolist()
    whole = torch.arange(21)
    assert torch.equal(at_index(table, whole), table)
    assert torch.equal(at_index(table, whole.to(torch.float64)), table)  # exactly, at both ends
    u = at_index(table, torch.tensor([0.5, 9.25, 19.999, -3.0, 25.0], dtype=torch.float64))
    u = u.tolist()
    assert u[0] == pytest.approx((t[0] + t[1]) / 2, abs=1e-12)
    assert u[1] == pytest.approx(t[9] + 0.25 * (t[10] - t[9]), abs=1e-12)
    assert t[19] < u[2] < t[20]
    assert (u[3], u[4]) == (t[0], t[20])  # clamped into the box
    fine = at_index(table, torch.linspace(0, 20, 2001, dtype=torch.float64))
    assert bool((fine.diff() >= 0).all())  # it rises with the index
    # the grid view's step takes it: a real index between two candidates steps between them
    s = torch.tensor([[0.3, -1.0]], dtype=torch.float64)
    mid = PENDULUM.step(s, torch.tensor([10.5], dtype=torch.float64))
    lo, hi = (PENDULUM.step(s, torch.tensor([k])) for k in (10, 11))
    assert float(lo[0, 1]) < float(mid[0, 1]) < float(hi[0, 1])  # velocity rises with torque
    assert torch.equal(PENDULUM.step(s, torch.tensor([7.0], dtype=torch.float64)),
                       PENDULUM.step(s, torch.tensor([7])))  # fmt: skip


def _fit(seed: int) -> tuple[Actor, DistillResult, torch.Tensor, torch.Tensor]:
    """An actor fitted to the smooth labels ``10 + 9 sin(s_0) cos(s_1)`` of 4,000 states."""
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(4000, 2, generator=torch.Generator().manual_seed(1)) * 4 - 2
    labels = 10 + 9 * torch.sin(s[:, 0]) * torch.cos(s[:, 1])
    actor = Actor((64,), "relu", g, state_dim=2, n_actions=21)
    result = fit_actor(
        actor, s[:3000], labels[:3000], s[3000:], labels[3000:], lr=3e-3, betas=(0.9, 0.999),
        eps=1e-8, batch_size=128, patience=10, max_epochs=300, generator=g,
    )  # fmt: skip
    return actor, result, s, labels


def test_the_actor_regresses_onto_its_labels_deterministically():
    actor, result, s, labels = _fit(0)
    spread = float(labels[3000:].var())
    assert result.val_loss < 0.02 * spread, (result, spread)  # it learned the function
    assert 0 < result.best_epoch <= result.epochs
    u = actor.greedy(s.double())
    assert u.dtype == torch.float64 and bool(((u > 0) & (u < 20)).all())
    assert float((u[3000:] - labels[3000:]).abs().mean()) < 0.3
    assert torch.equal(actor.nearest(s.double()), torch.round(u).long())
    again, result_again, _, _ = _fit(0)
    assert torch.equal(again.flat, actor.flat) and result_again == result  # same seed, same bits
    other, _, _, _ = _fit(1)
    assert not torch.equal(other.flat, actor.flat)
    state = actor.state_dict()
    assert float(state[HALF_KEY]) == 10.0 and len(state_layers(state)) == 2


@pytest.mark.parametrize("name", ["pendulum", "mountaincar_continuous"])
def test_an_actors_rollouts_compiled_and_on_torch(name):
    """The torch path is the definition (checked by hand); the compiled kernel gives the same
    values to float32 rounding of the actor's sums."""
    env = GRIDDED[name]
    s0 = env.reset_states(300, torch.Generator().manual_seed(0))
    actor = Actor((16,), "tanh", torch.Generator().manual_seed(0), state_dim=2, n_actions=21,
                  periodic=env.periodic, states=s0)  # fmt: skip
    assert actor.inputs(s0).shape == (300, 2 + len(env.periodic))  # the pendulum: cos, sin, thdot
    model = EquationsModel(env)
    assert not backends.compiled_rollouts(actor, model, "numba")  # not the Q-network kernels
    assert not backends.compiled_episodes(actor, model, "numba")
    assert backends.compiled_actor_rollouts(actor, model, "numba")
    assert not backends.compiled_actor_rollouts(actor, model, "torch")
    v = backends.rollout_values(model, actor, s0, 40, 0.99, "torch")
    # by hand: the grid view's equations at the actor's interpolated box action
    value, s, discount = torch.zeros(300, dtype=torch.float64), s0, 1.0
    alive = torch.ones(300, dtype=torch.bool)
    for _ in range(40):
        s_next = env.step(s, actor.greedy(s))
        value += torch.where(alive, discount * env.reward(s, actor.greedy(s), s_next), 0.0)
        alive &= ~env.terminal(s_next)
        s, discount = s_next, discount * 0.99
    assert torch.allclose(v, value, rtol=0, atol=1e-9)
    compiled = backends.rollout_values(model, actor, s0, 40, 0.99, "numba")
    scale = float(v.abs().max())
    assert float((compiled - v).abs().max()) <= 1e-5 * scale + 1e-9, (compiled - v).abs().max()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (("env=pendulum", "policy.actor=true", "dynamics=equations"),
         "policy.actor=true needs policy.distill=true"),
        (("env=cartpole", "policy.actor=true", "policy.distill=true", "targets.actions=all"),
         "policy.actor=true is invalid with env=cartpole"),
        (("env=pendulum", "experiment=offline", "policy.actor=true", "dynamics=equations",
          "dynamics.angles=null", "network.average=3"),
         "policy.actor=true is invalid with network.average > 1"),
    ],
)  # fmt: skip
def test_invalid_actor_settings_are_refused_before_any_work(overrides, message):
    with pytest.raises(config.ConfigError, match=message):
        typed_config(*overrides)


def test_the_actor_runs_on_either_dynamics():
    for dynamics in (("dynamics=learned",), ("dynamics=equations", "dynamics.angles=null")):
        cfg = typed_config("env=pendulum", "experiment=offline", "policy.actor=true", *dynamics)
        assert cfg.policy.actor and cfg.dynamics.name == dynamics[0].split("=")[1]


LEARNED_FIT = dict(
    members=3, hidden=(32, 32), activation="silu", lr=3e-3, batch_size=128, max_epochs=5,
    patience=10, val_fraction=0.2, termination="known", seed=0,
)  # fmt: skip


@pytest.mark.parametrize(
    ("name", "reward", "members_use", "penalty"),
    [
        ("pendulum", "known", "mean", 0.0),
        ("pendulum", "learned", "random_rollout", 0.0),
        ("pendulum", "known", "random_step", 0.5),
        ("mountaincar_continuous", "known", "mean", 0.0),
        ("mountaincar_continuous", "learned", "mean", 0.0),
    ],
)  # fmt: skip
def test_an_actors_rollouts_on_a_learned_model_compiled_and_on_torch(
    tmp_path, name, reward, members_use, penalty
):
    """On a learned ensemble the actor's index is the members' action input and a known reward
    is the env's at the interpolated box action: the compiled kernels
    (qmax.compiled.learned with the actor's policy) give the torch path's values and episodes
    to float32 rounding, with the same member draws."""
    from qmax import data
    from qmax.models import learned

    env = GRIDDED[name]
    d = data.load_or_collect(env, tmp_path, 2000, 0)
    fit = learned.EnsembleSettings(**LEARNED_FIT, reward=reward, periodic=env.periodic)
    ens = learned.fit_ensemble(d, fit)[0]
    pessimism = "penalty" if penalty else "none"
    use = learned.UseSettings(members_use=members_use, pessimism=pessimism, penalty=penalty,
                              error_horizon=10)  # fmt: skip
    clip = (float(d.r_t.min()), float(d.r_t.max())) if reward == "learned" else None

    def model(seed: int) -> learned.LearnedModel:
        return learned.LearnedModel(ens, use, env, reward=reward, reward_range=clip,
                                    generator=torch.Generator().manual_seed(seed))  # fmt: skip

    actor = Actor((16,), "tanh", torch.Generator().manual_seed(0), state_dim=2, n_actions=21,
                  periodic=env.periodic, states=d.s_t)  # fmt: skip
    assert backends.compiled_actor_rollouts(actor, model(0), "numba")
    assert backends.compiled_episodes(actor, model(0), "numba")
    assert not backends.compiled_rollouts(actor, model(0), "numba")  # not the Q-network's
    s0 = d.s_t[:600]
    v = backends.rollout_values(model(1), actor, s0, 40, 0.99, "torch")
    compiled = backends.rollout_values(model(1), actor, s0, 40, 0.99, "numba")
    scale = float(v.abs().max())
    assert scale > 0 and float((compiled - v).abs().max()) <= 1e-5 * scale, (
        (compiled - v).abs().max()
    )
    # the episodes of model_survival: the ensemble mean's, the same lengths (a short horizon)
    lengths, ended = backends.episodes(model(0), actor, s0[:200], 60, "numba")
    from qmax.method.evaluate import episode_lengths

    want, want_ended = episode_lengths(actor.greedy, model(0).mean, s0[:200], 60)
    assert torch.equal(lengths, want) and torch.equal(ended, want_ended)


def test_an_unset_actor_keeps_the_run_identity():
    from conftest import compose_config
    from qmax.experiment import identity

    def key(*overrides):
        return identity.run_key(config.as_plain(compose_config(*overrides)), version="v")

    base = ("env=pendulum", "experiment=offline", "dynamics=equations", "dynamics.angles=null")
    assert key(*base) != key(*base, "policy.actor=true")
    assert "policy.actor" not in config.params(config.as_plain(compose_config(*base)))


def test_a_real_actor_run_and_its_controller_in_gymnasium(tmp_path):
    """A small pendulum run with the actor: it fits and logs the actor's fit; its exported
    controller, in TorchScript and in ONNX, emits the actor's box action (between the
    candidates), which Gymnasium's step takes as it is."""
    from mlflow.tracking import MlflowClient

    from qmax import analysis
    from qmax.interop import export

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    run_id = small_run(
        uri, tmp_path, "env=pendulum", "mode=max", "dataset.size=400", "rollout.horizon=20",
        "eval.steps=60", "eval.episodes=20", "targets.actions=all", "policy.distill=true",
        "policy.actor=true",
    )  # fmt: skip
    run = MlflowClient(uri).get_run(run_id)
    m = run.data.metrics
    assert run.info.status == "FINISHED" and 0.0 <= m["success_rate"] <= 1.0
    assert m["distill_val_loss"] >= 0 and 0.0 <= m["policy_target_agreement"] <= 1.0
    assert m["actor_val_mse"] >= 0 and m["actor_epochs"] >= 1
    client = analysis.open_store(uri)
    state = export.load_checkpoint(client, run_id, 2)
    assert HALF_KEY in state
    actor = from_state(state, "relu")
    assert (
        actor.hidden == (64,)
        and actor.n_actions == 21
        and torch.equal(actor.state_dict()["0.weight"], state["0.weight"])
    )
    ctrl = export.from_run(client, run_id, 2)
    module = export.script(ctrl)
    table = torch.tensor(PENDULUM.action_values, dtype=torch.float64)
    genv = gymnasium.make(PENDULUM.gym_id)
    obs, _ = genv.reset(seed=0)
    sent = []
    for _ in range(60):
        o = torch.from_numpy(np.asarray(obs, dtype=np.float32)[None])
        box = module(o)
        assert box.dtype == torch.float32 and box.shape == (1, 1)
        s = torch.from_numpy(PENDULUM.get_state(genv.unwrapped)[None])
        assert float(box[0, 0]) == pytest.approx(float(at_index(table, actor.greedy(s))), abs=1e-3)
        assert int(module.action_index(o)[0]) == int(actor.nearest(s)[0]) or _near_half(actor, s)
        sent.append(float(box[0, 0]))
        obs, _, terminated, truncated, _ = genv.step(box[0].numpy())
        if terminated or truncated:
            break
    genv.close()
    assert all(-2.0 <= u <= 2.0 for u in sent)
    assert any(float(u) not in PENDULUM.action_values for u in sent)  # between the candidates
    # the exported controller as a behaviour policy (dataset=controller): its box actions are
    # logged as the nearest candidates
    from qmax.data import behaviour
    from qmax.envs import grid

    path = export.save(module, tmp_path / "actor.pt", export.metadata_of(ctrl))
    source = behaviour.load(str(path), PENDULUM)
    o = np.stack([genv.observation_space.sample() for _ in range(200)]).astype(np.float32)
    want = grid.nearest(
        np.asarray(PENDULUM.action_values), module(torch.from_numpy(o)).numpy()[:, 0]
    )
    assert np.array_equal(source.act(o), want) and want.dtype == np.int64
    d = behaviour.load_or_collect(PENDULUM, source, tmp_path / "cache", 400, 0, 0.0, 0.0)
    assert d.a_t.min() >= 0 and d.a_t.max() <= 20 and len(set(d.a_t.tolist())) > 1
    ort = pytest.importorskip("onnxruntime")
    path = export.save_onnx(ctrl, tmp_path / "actor.onnx", export.metadata_of(ctrl))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(0)
    th = torch.rand(10_000, generator=g) * 2 * math.pi - math.pi
    obs = torch.stack([torch.cos(th), torch.sin(th), torch.rand(10_000, generator=g) * 16 - 8], 1)
    onnx_box, onnx_u = session.run(None, {export.ONNX_INPUT: obs.numpy()})
    assert onnx_box.shape == (10_000, 1) and onnx_box.dtype == np.float32
    np.testing.assert_allclose(onnx_box, module(obs).numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(onnx_u[:, 0], module.actor_index(module.states(obs)).numpy(),
                               rtol=0, atol=1e-5)  # fmt: skip


def _near_half(actor: Actor, s: torch.Tensor) -> bool:
    """Whether the actor's index is within float32 rounding of a half (the controller sees the
    angle through float32 cos and sin, so its nearest candidate may round the other way)."""
    u = float(actor.greedy(s)[0])
    return abs(u - math.floor(u) - 0.5) < 1e-3


@pytest.mark.parametrize("dynamics", ["equations", "learned"])
def test_same_config_same_numbers_and_resume_is_exact(tmp_path, dynamics):
    """An actor's run, twice and resumed from its state after iteration 1: the same numbers and
    checkpoints, to the bit (its parameters and fit travel in the resume state), on the
    equations and on a learned model (its compiled kernels with the actor's policy)."""
    from conftest import same_and_resumed
    from qmax import data, loop
    from qmax.models import builders

    d = data.load_or_collect(PENDULUM, tmp_path, 600, 0)
    model_args = ("dynamics=learned", "dynamics.max_epochs=5", "dynamics.members=2",
                  "dynamics.angles=sincos") if dynamics == "learned" else ()  # fmt: skip
    small = (
        "env=pendulum", "mode=max", "targets.actions=all", "policy.distill=true",
        "policy.actor=true", "fit.patience=3", "fit.max_epochs=20", "rollout.horizon=20",
        "eval.episodes=10", "eval.steps=60", "eval.probe_points=11", "iterations=4",
        "policy.patience=3", *model_args,
    )  # fmt: skip
    cfg = typed_config(*small)

    def run(on_iteration=None, resume=None):
        s = loop.Settings.of(cfg)
        model = builders.build(cfg.dynamics, PENDULUM, d, str(tmp_path / "models"), cfg.seed)
        return loop.run_loop(d, s, env=PENDULUM, model=model, on_iteration=on_iteration,
                             resume=resume)  # fmt: skip

    full = same_and_resumed(run)
    assert HALF_KEY in full[-1].q_state and "actor_val_mse" in full[-1].metrics
    if dynamics == "learned":  # its checks against the equations ran
        assert "policy_value_true" in full[-1].metrics
