"""qmax.models.learned.angles: a learned model that takes the env's periodic state variables as
angles (dynamics.angles=sincos): sine and cosine inputs, the wrapped change, wrapped next
states and wrapped errors, in torch and in the compiled kernels; no effect without angles."""

import math
import tempfile

import pytest
import torch

from conftest import typed_config
from qmax import data
from qmax.compiled import learned as learned_kernels
from qmax.envs import acrobot, cartpole
from qmax.experiment.config import ConfigError
from qmax.method import backends
from qmax.method.networks import QNetwork
from qmax.models import learned
from qmax.models.learned import angles

FIT = dict(
    members=3, hidden=(64, 64), activation="silu", lr=3e-3, batch_size=256, max_epochs=8,
    patience=10, val_fraction=0.2, reward="known", seed=0,
)  # fmt: skip
MEAN = learned.UseSettings(members_use="mean", pessimism="none", penalty=0.0, error_horizon=20)


def test_wrap_features_and_differences():
    x = torch.tensor([-3 * math.pi, -math.pi, -1.0, 0.0, 3.0, math.pi, 7.0], dtype=torch.float64)
    w = angles.wrap(x)
    assert bool(((w >= -math.pi) & (w < math.pi)).all())
    assert torch.allclose(torch.sin(w), torch.sin(x)) and torch.allclose(torch.cos(w), torch.cos(x))
    assert torch.equal(w[2:5], x[2:5])  # inside: unchanged
    s = torch.tensor([[3.1, 0.5, 2.0], [-3.1, -0.5, 1.0]], dtype=torch.float64)
    f = angles.features(s, (0,))
    assert f.shape == (2, 4) and torch.equal(f[:, 2:], s[:, 1:])
    assert torch.equal(f[:, 0], torch.sin(s[:, 0])) and torch.equal(f[:, 1], torch.cos(s[:, 0]))
    assert angles.feature_columns(3, (0,)) == [(0, "sin"), (0, "cos"), (1, "raw"), (2, "raw")]
    # a crossing of +-pi is a small change, not a jump of 2 pi
    change = angles.wrapped_change(s[:1], s[1:], (0,))
    assert abs(float(change[0, 0]) - (2 * math.pi - 6.2)) < 1e-12
    assert float(change[0, 1]) == -1.0
    assert angles.features(s, ()) is s and angles.wrap_columns(s, ()) is s


@pytest.fixture(scope="module")
def acrobot_data():
    return data.load_or_collect(acrobot.ENV, tempfile.mkdtemp(), 20_000, 0)  # crosses +-pi


@pytest.fixture(scope="module")
def angle_model(acrobot_data):
    fit = learned.EnsembleSettings(**FIT, termination="learned", periodic=acrobot.ENV.periodic)
    ens, report, val_idx, classifier = learned.fit_ensemble(acrobot_data, fit)
    return learned.LearnedModel(
        ens, MEAN, acrobot.ENV, reward="known", generator=torch.Generator(), report=report,
        val_idx=val_idx, classifier=classifier,
    )  # fmt: skip


def test_the_angle_model_predicts_wrapped_states_and_its_kernels_agree(angle_model, acrobot_data):
    m, d = angle_model, acrobot_data
    assert m.ens.periodic == (0, 1) and m.ens.norm.x_mean.shape == (4 + 2 + 1,)
    assert m.classifier.net.periodic == (0, 1) and m.classifier.net.norm.x_mean.shape == (6,)
    # the data crosses +-pi; the model's targets do not jump
    raw = d.s_tp1 - d.s_t
    assert float(raw[:, 1].abs().max()) > 6.0
    assert float(angles.wrapped_change(d.s_t, d.s_tp1, (0, 1))[:, :2].abs().max()) < math.pi
    net = QNetwork((64,), "relu", torch.Generator().manual_seed(0), state_dim=4, n_actions=3)
    # states near +-pi (a step from them may cross), and others
    near = (d.s_tp1[:, :2].abs() > 3.0).any(1)
    s_0 = torch.cat((d.s_tp1[near][:200], d.s_tp1[:200]))
    nxt = m.mean(s_0, net.greedy(s_0)).s_tp1
    assert bool(((nxt[:, :2] >= -math.pi) & (nxt[:, :2] < math.pi)).all())
    # one compiled step of every row on member 1 against torch's: the sin/cos inputs, the wrap
    draws = torch.ones(s_0.shape[0], dtype=torch.int64)
    s_k, _, term_k = learned_kernels.step(m._compiled, acrobot.ENV, net, s_0, draws)
    tr = m._step(1, 0.0)(s_0, net.greedy(s_0))
    assert torch.allclose(s_k, tr.s_tp1, atol=1e-5), float((s_k - tr.s_tp1).abs().max())
    assert float((term_k == tr.terminal_t).double().mean()) >= 0.99
    crossed = (s_0[:, :2] - tr.s_tp1[:, :2]).abs().amax(1) > math.pi  # wrapped by the step
    assert bool(crossed.any()), "no row crosses +-pi in one step: pick other start states"
    torch_v = m.rollout_values(net.greedy, s_0, 100, 0.99)
    kernel_v = backends.rollout_values(m, net, s_0, 100, 0.99, "numba")
    assert torch.allclose(torch_v, kernel_v, atol=1e-6), float((torch_v - kernel_v).abs().max())
    lt, tt = backends.episodes(m, net, s_0, 300, "torch")
    lk, tk = backends.episodes(m, net, s_0, 300, "numba")
    assert float((lt == lk).double().mean()) >= 0.99 and float((tt == tk).double().mean()) >= 0.99


def test_the_angle_models_errors_are_wrapped(angle_model, acrobot_data):
    q = angle_model.quality_metrics(acrobot_data)
    held = acrobot_data.subset(angle_model.val_idx)
    tr = angle_model.mean(held.s_t, held.a_t)
    err = angles.difference(tr.s_tp1, held.s_tp1, (0, 1))[:, 1]
    assert math.isclose(q["model_val_rmse_theta2"], float(err.square().mean().sqrt()))
    assert q["model_val_rmse_theta2"] < 0.1  # no 2 pi in the error of a state that is right


def test_without_angles_the_option_changes_nothing(tmp_path):
    """Cart-pole has no periodic variable: dynamics.angles=sincos is the raw model, the same
    cache entry and numbers; with dynamics=equations the option is an error."""
    d = data.load_or_collect(cartpole.ENV, tmp_path, 1000, 0)
    raw = typed_config("dynamics=learned", "dynamics.max_epochs=3").dynamics
    fit, _ = learned.settings(raw, cartpole.ENV.periodic)
    fit_sc, _ = learned.settings(
        typed_config(
            "dynamics=learned", "dynamics.max_epochs=3", "dynamics.angles=sincos"
        ).dynamics,
        cartpole.ENV.periodic,
    )
    assert fit == fit_sc and fit.periodic == ()
    assert learned.fit.cache_metadata(d, fit) == learned.fit.cache_metadata(d, fit_sc)
    fit_ac, _ = learned.settings(
        typed_config("dynamics=learned", "dynamics.angles=sincos").dynamics, acrobot.ENV.periodic
    )
    assert fit_ac.periodic == (0, 1)
    assert "periodic" not in learned.fit.cache_metadata(d, fit)["settings"]
    with pytest.raises(
        ConfigError, match="dynamics.angles=sincos is invalid with dynamics=equations"
    ):
        typed_config("dynamics.angles=sincos")


def test_elites_keep_the_members_of_lowest_held_out_error_and_weight_decay_moves_the_fit(
    acrobot_data,
):
    base = learned.EnsembleSettings(**FIT, termination="known")
    ens, report, _, _ = learned.fit_ensemble(acrobot_data, base)
    elite, rep_e, _, _ = learned.fit_ensemble(
        acrobot_data, learned.EnsembleSettings(**FIT, termination="known", elites=2)
    )
    assert elite.members == 2 and rep_e.val_mse == report.val_mse  # the same fit, then a choice
    best = sorted(sorted(range(3), key=lambda e: report.val_mse[e])[:2])
    for w_e, w in zip(elite.weights, ens.weights, strict=True):
        assert torch.equal(w_e, w[best])
    decayed, _, _, _ = learned.fit_ensemble(
        acrobot_data, learned.EnsembleSettings(**FIT, termination="known", weight_decay=1e-2)
    )
    assert not torch.equal(decayed.weights[0], ens.weights[0])
    assert decayed.weights[0].norm() < ens.weights[0].norm()
    d = acrobot_data
    assert "elites" not in learned.fit.cache_metadata(d, base)["settings"]
    assert learned.fit.cache_metadata(d, base) != learned.fit.cache_metadata(
        d, learned.EnsembleSettings(**FIT, termination="known", elites=2)
    )
    with pytest.raises(ConfigError, match="dynamics.elites=9 is invalid"):
        typed_config("dynamics=learned", "dynamics.elites=9")


def test_probabilistic_members_fit_a_mean_and_a_variance_and_roll_out_their_means(acrobot_data):
    """dynamics.loss=gaussian_nll: members with a mean and a soft-bounded log-variance per
    output, fitted by the Gaussian NLL, stopped by the held-out MSE of their means; the kept
    ensemble is the mean head (the shape of an MSE ensemble, so the kernels take it), and the
    cache key changes only with the option."""
    from qmax.models.learned import fit as fit_mod

    base = learned.EnsembleSettings(**FIT, termination="known")
    nll = learned.EnsembleSettings(**FIT, termination="known", loss="gaussian_nll")
    ens, report, val_idx, _ = learned.fit_ensemble(acrobot_data, base)
    prob, rep_p, val_p, _ = learned.fit_ensemble(acrobot_data, nll)
    assert [w.shape for w in prob.weights] == [w.shape for w in ens.weights]
    assert torch.equal(val_idx, val_p)  # the same split
    assert not torch.equal(prob.weights[0], ens.weights[0])  # another loss, another fit
    # the report's validation numbers are the MSE of the means (comparable with MSE members')
    d = acrobot_data
    x = torch.cat((d.s_t, d.a_t.double().unsqueeze(-1)), dim=-1)[val_p]
    y = fit_mod._targets(d, "known")[val_p]
    z_x = ((x - prob.norm.x_mean) / prob.norm.x_std).to(torch.float32)
    z_y = ((y - prob.norm.y_mean) / prob.norm.y_std).to(torch.float32)
    mse = fit_mod._mse(prob.forward(z_x), z_y.expand(prob.members, *z_y.shape))
    assert torch.allclose(mse, torch.tensor(rep_p.val_mse), rtol=1e-5)
    # the bounds of the log-variance and the loss's value at a known point
    raw = torch.tensor([-100.0, 0.0, 100.0])
    lv = fit_mod.bounded_logvar(raw)
    assert lv[0] > fit_mod.MIN_LOGVAR - 1e-3 and lv[2] < fit_mod.MAX_LOGVAR + 1e-3  # soft bounds
    assert lv[0] < lv[1] < lv[2]
    pred = torch.zeros(1, 1, 2)  # mu = 0, raw lv = 0
    target = torch.ones(1, 1, 1)
    lv0 = float(fit_mod.bounded_logvar(torch.zeros(1)))
    want = 0.5 * (math.exp(-lv0) + lv0)
    assert float(fit_mod._gaussian_nll(pred, target)) == pytest.approx(want, rel=1e-6)
    # in the cache key only when set
    assert "loss" not in learned.fit.cache_metadata(d, base)["settings"]
    assert learned.fit.cache_metadata(d, nll)["settings"]["loss"] == "gaussian_nll"
    with pytest.raises(ConfigError, match="dynamics.loss='laplace' is invalid"):
        typed_config("dynamics=learned", "dynamics.loss=laplace")
    assert (
        typed_config("dynamics=learned", "dynamics.loss=gaussian_nll").dynamics.loss
        == "gaussian_nll"
    )
