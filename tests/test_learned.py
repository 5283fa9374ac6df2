"""qmax.models.learned: the ensemble's fit on held-out data, its on-disk cache, rollouts on it (member
use, pessimism), the config, and one real `dynamics=learned` run end to end."""

import json
import logging
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from qmax import data
from qmax.envs import cartpole
from qmax.experiment.config import ConfigError, QmaxConfig, typed, validate
from qmax.method.evaluate import evaluate
from qmax.method.networks import QNetwork
from qmax.method.rollout import rollout_values
from qmax.models import EquationsModel, learned

CARTPOLE_SHAPE = {
    "state_dim": 4,
    "n_actions": 2,
}  # the paper's network: 4 state variables, 2 actions

ROOT = Path(__file__).resolve().parents[1]
SIZE = 3000
# Small and fast (~1-2 s on one core for 3,000 transitions), yet a real fit: 3 members, 64-64.
FIT = learned.EnsembleSettings(
    members=3,
    hidden=(64, 64),
    activation="silu",
    lr=3e-3,
    batch_size=128,
    max_epochs=40,
    patience=10,
    val_fraction=0.2,
    reward="known",
    termination="known",
    seed=0,
)
MEAN = learned.UseSettings(members_use="mean", pessimism="none", penalty=0.0, error_horizon=10)
# One step of the cart-pole is 0.02 s: the state change is a smooth, nearly linear function of
# (s, a), so a fitted MLP explains far more than 99.9% of its variance on held-out transitions
# (about 1e-5 unexplained after 40 epochs); a constant predictor would leave 1. A fit that is
# broken (wrong targets, unstandardised outputs, members mixed up) leaves far more than 1e-3.
MAX_VAL_NMSE = 1e-3


@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> data.Transitions:
    return data.load_or_collect(cartpole.ENV, tmp_path_factory.mktemp("data"), SIZE, 0)


@pytest.fixture(scope="module")
def fitted(small_data):
    return learned.fit_ensemble(small_data, FIT)[:3]


def model_of(fitted, use=MEAN, seed=0, reward="known") -> learned.LearnedModel:
    ens, report, val_idx = fitted
    return learned.LearnedModel(
        ens,
        use,
        cartpole.ENV,
        reward=reward,
        generator=torch.Generator().manual_seed(seed),
        report=report,
        val_idx=val_idx,
    )


def balancing_policy(s: torch.Tensor) -> torch.Tensor:
    """A fixed, decent hand policy (push toward the side the pole falls to)."""
    return ((s[:, 2] + 0.5 * s[:, 3] + 0.05 * s[:, 1]) > 0).long()


def start_states(d: data.Transitions, n: int = 300) -> torch.Tensor:
    return d.s_tp1[~d.terminal_t][:n]


# -- the fit ------------------------------------------------------------------------------------
def test_ensemble_fits_held_out_transitions(small_data, fitted):
    ens, report, val_idx = fitted
    assert ens.members == FIT.members and ens.outputs == 4
    assert len(val_idx) == round(SIZE * FIT.val_fraction)
    errors = learned.one_step_errors(model_of(fitted), small_data.subset(val_idx))
    for name in cartpole.ENV.state_names:
        assert errors[f"model_val_nmse_{name}"] < MAX_VAL_NMSE, (name, errors)
        # rmse in state units agrees with nmse * variance of the held-out state change
        var = float(
            (small_data.s_tp1 - small_data.s_t)[val_idx, cartpole.ENV.state_names.index(name)].var()
        )
        assert errors[f"model_val_rmse_{name}"] == pytest.approx(
            math.sqrt(errors[f"model_val_nmse_{name}"] * var), rel=1e-9
        )
    assert all(0 <= e <= FIT.max_epochs for e in report.best_epoch)
    assert all(v < MAX_VAL_NMSE for v in report.val_mse)  # standardised: about the same scale


def test_fit_is_seeded_and_members_differ(small_data, fitted):
    ens, _, val_idx = fitted
    quick = {**FIT.__dict__, "max_epochs": 2}
    a, _, idx_a, _ = learned.fit_ensemble(small_data, learned.EnsembleSettings(**quick))
    b, _, idx_b, _ = learned.fit_ensemble(small_data, learned.EnsembleSettings(**quick))
    assert torch.equal(idx_a, idx_b)
    assert all(torch.equal(x, y) for x, y in zip(a.weights, b.weights, strict=True))
    # Members start and shuffle differently: their predictions disagree a little.
    z = ens.predict_z(small_data.s_t[:100], small_data.a_t[:100])  # (E, 100, 4)
    assert float(z.std(0).mean()) > 0


def test_learned_reward_output(small_data):
    fit = learned.EnsembleSettings(**{**FIT.__dict__, "reward": "learned", "members": 2})
    ens, report, val_idx, _ = learned.fit_ensemble(small_data, fit)
    assert ens.outputs == 5
    model = learned.LearnedModel(
        ens,
        MEAN,
        cartpole.ENV,
        reward="learned",
        generator=torch.Generator(),
        report=report,
        val_idx=val_idx,
    )
    errors = learned.one_step_errors(model, small_data.subset(val_idx))
    assert errors["model_val_nmse_r"] < 0.01  # the reward varies little over one step: 99%
    tr = model(small_data.s_t[:50], small_data.a_t[:50])
    assert not torch.equal(tr.r_t, cartpole.reward(tr.s_tp1))  # it is the learned output


def test_known_reward_and_termination_on_the_predicted_state(small_data, fitted):
    tr = model_of(fitted)(small_data.s_t, small_data.a_t)
    assert tr.s_tp1.dtype == torch.float64 and tr.r_t.dtype == torch.float64
    assert torch.equal(tr.r_t, cartpole.reward(tr.s_tp1))
    assert torch.equal(tr.terminal_t, cartpole.terminal(tr.s_tp1))
    # Near the bounds the model and the data agree on termination almost always.
    assert float((tr.terminal_t == small_data.terminal_t).double().mean()) > 0.99


# -- rollouts on the ensemble -------------------------------------------------------------------
def test_mean_rollouts_track_the_true_equations(small_data, fitted):
    s_0 = start_states(small_data)
    v_true = rollout_values(EquationsModel(cartpole.ENV), balancing_policy, s_0, 100, 0.99)
    v_model = model_of(fitted).rollout_values(balancing_policy, s_0, 100, 0.99)
    assert float((v_model - v_true).abs().mean()) < 0.05 * float(v_true.mean())


def test_pessimistic_rollouts_are_never_above_the_plain_ones(small_data, fitted):
    s_0, horizon, gamma = start_states(small_data), 60, 0.99
    plain = model_of(fitted).rollout_values(balancing_policy, s_0, horizon, gamma)

    # penalty: the same (mean) trajectory with every reward lowered by c * u, u >= 0.
    pen = learned.UseSettings("mean", "penalty", 1.0, 10)
    penalised = model_of(fitted, pen).rollout_values(balancing_policy, s_0, horizon, gamma)
    assert bool((penalised <= plain).all())
    assert bool((penalised < plain).any())
    zero = learned.UseSettings("mean", "penalty", 0.0, 10)
    assert torch.equal(
        model_of(fitted, zero).rollout_values(balancing_policy, s_0, horizon, gamma), plain
    )

    # min_members: below every member's own rollout, hence below a random member per row.
    mins = model_of(fitted, learned.UseSettings("mean", "min_members", 0.0, 10))
    v_min = mins.rollout_values(balancing_policy, s_0, horizon, gamma)
    ens = fitted[0]
    for e in range(ens.members):
        member = learned.StepModel(ens, cartpole.ENV, select=e, reward="known")
        assert bool((v_min <= rollout_values(member, balancing_policy, s_0, horizon, gamma)).all())
    per_row = model_of(fitted, learned.UseSettings("random_rollout", "none", 0.0, 10))
    assert bool((v_min <= per_row.rollout_values(balancing_policy, s_0, horizon, gamma)).all())
    # Not a theorem for the mean model (its trajectory is no member's), but so on average.
    assert float(v_min.mean()) <= float(plain.mean())


@pytest.mark.parametrize("members_use", ["random_step", "random_rollout"])
def test_random_member_use_is_seeded(small_data, fitted, members_use):
    s_0, use = start_states(small_data, 100), learned.UseSettings(members_use, "none", 0.0, 10)
    a = model_of(fitted, use, seed=3).rollout_values(balancing_policy, s_0, 40, 0.99)
    b = model_of(fitted, use, seed=3).rollout_values(balancing_policy, s_0, 40, 0.99)
    c = model_of(fitted, use, seed=4).rollout_values(balancing_policy, s_0, 40, 0.99)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_open_loop_error_is_zero_for_the_true_model_and_grows_with_k(small_data, fitted):
    s_0 = small_data.s_t[:200]
    rmse, counted = learned.open_loop_errors(
        EquationsModel(cartpole.ENV), cartpole.ENV, s_0, 10, balancing_policy
    )
    assert float(rmse.abs().max()) == 0.0 and 0 < counted <= 1
    model = model_of(fitted).mean
    short, _ = learned.open_loop_errors(model, cartpole.ENV, s_0, 2, balancing_policy)
    long, _ = learned.open_loop_errors(model, cartpole.ENV, s_0, 20, balancing_policy)
    assert bool((long > short).all())


# -- the cache ----------------------------------------------------------------------------------
def test_cache_is_reused_and_a_corrupt_cache_is_rebuilt(tmp_path, small_data, caplog):
    caplog.set_level(logging.INFO, logger="qmax.models.learned")
    fit = learned.EnsembleSettings(**{**FIT.__dict__, "max_epochs": 3, "members": 2})
    ens, report, val_idx, _, cached = learned.load_or_fit(small_data, fit, tmp_path)
    assert not cached
    pt, meta = learned.cache_paths(tmp_path, learned.cache_metadata(small_data, fit))
    assert pt.exists() and meta.exists()
    assert json.loads(meta.read_text())["metadata"]["settings"]["members"] == 2

    ens2, report2, val_idx2, _, cached2 = learned.load_or_fit(small_data, fit, tmp_path)
    assert cached2 and report2 == report and torch.equal(val_idx2, val_idx)
    assert all(torch.equal(a, b) for a, b in zip(ens.weights, ens2.weights, strict=True))
    assert "using cache" in caplog.text

    # Another model seed is another cache entry (the old one stays).
    other = learned.EnsembleSettings(**{**fit.__dict__, "seed": 1})
    assert learned.cache_paths(tmp_path, learned.cache_metadata(small_data, other))[0] != pt

    caplog.clear()
    pt.write_bytes(pt.read_bytes()[:-50] + b"x" * 50)  # corrupt the weights file
    ens3, _, _, _, cached3 = learned.load_or_fit(small_data, fit, tmp_path)
    assert not cached3
    assert "rebuilding" in caplog.text and "checksum" in caplog.text
    assert all(torch.equal(a, b) for a, b in zip(ens.weights, ens3.weights, strict=True))
    assert learned.load_or_fit(small_data, fit, tmp_path)[4]  # the rebuilt cache is valid

    caplog.clear()
    meta.write_text("{not json")
    assert not learned.load_or_fit(small_data, fit, tmp_path)[4]
    assert "unreadable" in caplog.text


# -- config -------------------------------------------------------------------------------------
@pytest.fixture()
def compose_cfg():
    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(ROOT))
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        yield lambda overrides: compose(config_name="config", overrides=overrides)
    GlobalHydra.instance().clear()


def test_config_composes_and_validates(compose_cfg):
    cfg = compose_cfg(["dynamics=learned"])
    validate(cfg)
    assert cfg.dynamics.name == "learned" and cfg.dynamics.members == 5
    assert list(cfg.dynamics.hidden) == [64, 64]
    fit, use = learned.settings(typed(cfg).dynamics)
    assert fit.reward == "known" and use.members_use == "mean" and use.pessimism == "none"

    equations = compose_cfg(["dynamics=equations"])
    validate(equations)  # needs none of the learned keys
    assert equations.dynamics.members is None

    with pytest.raises(ConfigError, match="dynamics.members"):
        validate(compose_cfg(["dynamics=learned", "dynamics.members=0"]))
    with pytest.raises(Exception, match="pessimism"):  # not an enum value: Hydra rejects it
        compose_cfg(["dynamics=learned", "dynamics.pessimism=optimism"])
    for use in ("random_step", "random_rollout"):
        validate(compose_cfg(["dynamics=learned", f"dynamics.members_use={use}"]))


# -- a real run ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_learned_run_end_to_end(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    cmd = [
        sys.executable, str(ROOT / "src" / "main.py"), "experiment=smoke", "dynamics=learned",
        "dynamics.members=2", "dynamics.max_epochs=15", "dynamics.error_horizon=5",
        f"dataset.cache_dir={tmp_path}/cache", f"tracking.uri={uri}",
        f"hydra.run.dir={tmp_path}/run",
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert list((tmp_path / "cache").glob("learned_model_*.pt"))

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("qmax-cartpole")
    (run,) = client.search_runs([exp.experiment_id])
    assert run.info.status == "FINISHED"
    assert run.data.tags["dynamics"] == "learned"
    assert run.data.params["dynamics.members"] == "2"

    def history(name):
        return {m.step: m.value for m in client.get_metric_history(run.info.run_id, name)}

    once = [f"model_val_rmse_{v}" for v in cartpole.ENV.state_names]
    once += [f"model_kstep_random_rmse_{v}" for v in cartpole.ENV.state_names] + [
        "model_fit_epochs"
    ]
    for name in once:
        assert list(history(name)) == [0], name
    for v in cartpole.ENV.state_names:
        assert 0 < history(f"model_val_nmse_{v}")[0] < 1
    steps = [0, 1, 2]  # experiment=smoke: 3 iterations
    value, true, gap = (
        history("policy_value"),
        history("policy_value_true"),
        history("policy_value_gap"),
    )
    assert (
        sorted(value)
        == sorted(true)
        == sorted(gap)
        == sorted(history("model_kstep_greedy_rmse_x"))
        == sorted(history("model_survival"))
        == steps
    )
    assert all(0.0 <= v <= 1.0 for v in history("model_survival").values())
    for i in steps:
        assert gap[i] == pytest.approx(value[i] - true[i], abs=1e-9)

    # The checkpoints' greedy policies, evaluated on the true cart-pole, give the logged numbers.
    success, length = history("success_rate"), history("mean_episode_length")
    starts = cartpole.reset_states(20, torch.Generator().manual_seed(0))  # smoke: 20 episodes
    for i in steps:
        local = client.download_artifacts(
            run.info.run_id, f"checkpoints/q_iter_{i:03d}.pt", str(tmp_path)
        )
        state = torch.load(local, weights_only=True)
        net = QNetwork((64,), "relu", torch.Generator(), **CARTPOLE_SHAPE)
        net.load_state_dict(state)
        ev = evaluate(
            net.greedy, EquationsModel(cartpole.ENV), starts, 200, success="survive"
        )  # smoke: 200 steps
        assert ev.success_rate == success[i]
        assert ev.mean_episode_length == pytest.approx(length[i], abs=1e-9)


@pytest.mark.parametrize("average", [1, 2])
def test_the_loop_on_a_learned_model_logs_its_checks_also_for_an_averaged_policy(
    small_data, fitted, compose_cfg, average
):
    """``network.average > 1`` makes pi_i greedy on a wider network (the members' hidden units
    side by side): the learned model's checks of pi_i take that network as it is."""
    from qmax import glossary, loop

    cfg = typed(
        compose_cfg(
            ["experiment=smoke", "dynamics=learned", f"network.average={average}", "iterations=3"]
        )
    )
    results = loop.run_loop(
        small_data, loop.Settings.of(cfg), env=cartpole.ENV, model=model_of(fitted)
    )
    for r in results:
        m = r.metrics
        assert m["policy_value_gap"] == pytest.approx(m["policy_value"] - m["policy_value_true"])
        assert 0.0 <= m["model_survival"] <= 1.0  # by default with a learned model
        assert all(glossary.known(name) for name in m), sorted(set(m) - set(glossary.METRICS))
    assert results[-1].q_state["0.weight"].shape[0] == 64 * average  # the averaged policy


def test_dataset_digest_is_user_datas_digest_of_the_required_arrays_unnamed():
    """One hash: the cache key's digest is ``sha256`` of the five arrays' bytes in order (no
    names, no episode starts), the run identity's the same with each array's name before it."""
    import hashlib

    from qmax.data import Transitions, user_data

    g = torch.Generator().manual_seed(0)
    tr = Transitions(
        s_t=torch.randn(6, 2, generator=g, dtype=torch.float64),
        a_t=torch.randint(2, (6,), generator=g),
        r_t=torch.randn(6, generator=g, dtype=torch.float64),
        s_tp1=torch.randn(6, 2, generator=g, dtype=torch.float64),
        terminal_t=torch.tensor([False, False, True, False, False, True]),
        episode_start=torch.tensor([True, False, False, True, False, False]),
    )
    names = ("s_t", "a_t", "r_t", "s_tp1", "terminal_t")
    unnamed = hashlib.sha256(b"".join(getattr(tr, k).numpy().tobytes() for k in names))
    assert learned.dataset_digest(tr) == unnamed.hexdigest()
    named = hashlib.sha256(
        b"".join(k.encode() + getattr(tr, k).numpy().tobytes() for k in (*names, "episode_start"))
    )
    assert user_data.digest(tr) == named.hexdigest()
