"""qmax.loop.run_loop on a small real dataset: determinism, the modes' invariants, the
per-iteration callback, resuming, and that max-mode targets learn to balance."""

import dataclasses
import math

import pytest
import torch

from conftest import typed_config
from qmax import analysis, choices, data, envs, loop
from qmax.envs import cartpole
from qmax.method.evaluate import evaluate
from qmax.models import EquationsModel

# Small settings (the data is passed in, so dataset.size plays no part).
SMALL = (
    "fit.patience=5", "fit.max_epochs=30", "rollout.horizon=50", "eval.episodes=50",
    "eval.steps=500", "eval.probe_points=101", "iterations=3",
)  # fmt: skip


@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> data.Transitions:
    return data.load_or_collect(cartpole.ENV, tmp_path_factory.mktemp("data"), 2000, 0)


def run(d, *overrides, env=cartpole.ENV, on_iteration=None, resume=None):
    """The loop on ``d`` with the small settings plus ``overrides`` (Hydra syntax)."""
    cfg = typed_config(*SMALL, *overrides)
    model = EquationsModel(env)
    return loop.run_loop(
        d, loop.Settings.of(cfg), env=env, model=model, on_iteration=on_iteration, resume=resume
    )


def untimed(metrics: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in metrics.items() if not k.startswith("time_")}


def assert_same_results(a: loop.IterationResult, b: loop.IterationResult) -> None:
    assert a.iteration == b.iteration
    assert untimed(a.metrics) == untimed(b.metrics)
    assert a.q_state.keys() == b.q_state.keys()
    assert all(torch.equal(a.q_state[k], b.q_state[k]) for k in a.q_state)
    assert torch.equal(a.probe_targets, b.probe_targets)


@pytest.fixture(scope="module")
def max_run(small_data):
    return run(small_data, "mode=max", "seed=0")


def test_model_survival_is_logged_where_it_is_more_than_the_evaluation(max_run, small_data):
    # eval.survival=null (default): under the true equations with a simulator it is not computed
    assert all("model_survival" not in r.metrics for r in max_run)
    assert all("time_survival_s" not in r.metrics for r in max_run)
    asked = run(small_data, "mode=max", "seed=0", "eval.survival=true")
    for with_it, without in zip(asked, max_run, strict=True):
        assert 0.0 <= with_it.metrics.pop("model_survival") <= 1.0
        assert with_it.metrics["time_survival_s"] >= 0.0
        assert_same_results(with_it, without)  # it draws nothing from any random stream
    pick = lambda *o: loop.Settings.of(typed_config(*o)).eval.survival  # noqa: E731
    assert (
        not pick() and pick("eval.survival=true") and not pick("eval=none", "eval.survival=false")
    )
    assert pick("dynamics=learned") and pick("eval=none")  # auto: where it is the offline metric


@pytest.mark.parametrize("actions", ["data", "all"])
def test_max_mode_rollouts_stopped_at_the_running_max_change_no_number(small_data, actions):
    """With the env's reward bound, max mode stops the probe's rollouts (and all-action targets'
    other actions') once they cannot exceed m_{i-1}: the results equal those without the bound."""
    unbounded = dataclasses.replace(cartpole.ENV, reward_max=None)
    extra = ("mode=max", "seed=1", f"targets.actions={actions}", "iterations=4")
    for a, b in zip(run(small_data, *extra), run(small_data, *extra, env=unbounded), strict=True):
        assert_same_results(a, b)


def test_results_have_the_documented_shape(max_run):
    assert [r.iteration for r in max_run] == [0, 1, 2]
    for r in max_run:
        assert r.probe_targets.shape == (2, 101) and r.probe_targets.dtype == torch.float64
        assert set(r.q_state) == {"0.weight", "0.bias", "2.weight", "2.bias"}
        assert all(math.isfinite(v) for v in r.metrics.values())
        assert 0.0 <= r.metrics["success_rate"] <= 1.0
        assert 1.0 <= r.metrics["mean_episode_length"] <= 500.0
    assert "greedy_changed" not in max_run[0].metrics
    assert all("greedy_changed" in r.metrics for r in max_run[1:])


def test_same_seed_same_results(small_data, max_run):
    again = run(small_data, "mode=max", "seed=0")
    for a, b in zip(max_run, again, strict=True):
        assert_same_results(a, b)


def test_different_seed_different_results(small_data, max_run):
    other = run(small_data, "mode=max", "seed=1")
    # Another seed: another split and another initialisation, hence another Q_0.
    assert max_run[0].metrics["fit_val_mse"] != other[0].metrics["fit_val_mse"]
    assert not torch.equal(max_run[0].q_state["0.weight"], other[0].q_state["0.weight"])
    assert untimed(max_run[-1].metrics) != untimed(other[-1].metrics)


def test_baseline_policy_value_equals_target_mean(small_data):
    results = run(small_data, "mode=baseline")
    for r in results:
        assert r.metrics["policy_value"] == r.metrics["target_mean"]


def test_max_mode_targets_never_decrease(max_run):
    means = [r.metrics["target_mean"] for r in max_run]
    print("max mode target_mean:", means)
    assert all(a <= b for a, b in zip(means, means[1:], strict=False))
    for r in max_run:
        assert r.metrics["policy_value"] <= r.metrics["target_mean"]
    # The running max is kept for the probe states too.
    for a, b in zip(max_run, max_run[1:], strict=False):
        assert bool((b.probe_targets >= a.probe_targets).all())
    # Iteration 0's max is the baseline: m_0 = v_0.
    assert max_run[0].metrics["policy_value"] == max_run[0].metrics["target_mean"]


def test_probe_end_points_are_terminal_and_get_their_reward(max_run):
    probe = cartpole.ENV.probe.states(101)
    assert torch.equal(probe[:, 2], torch.linspace(-0.2095, 0.2095, 101, dtype=torch.float64))
    tr = EquationsModel(cartpole.ENV)(
        torch.cat((probe, probe)), torch.tensor([0] * 101 + [1] * 101)
    )
    y = max_run[-1].probe_targets.reshape(-1)
    assert bool(tr.terminal_t[[0, 100, 101, 201]].all())
    assert torch.equal(y[tr.terminal_t], tr.r_t[tr.terminal_t])


def test_fqi_mode_runs(small_data):
    results = run(small_data, "mode=fqi")
    assert len(results) == 3
    for r in results:
        assert all(math.isfinite(v) for v in r.metrics.values())
    # Targets bootstrap from Q, not from the rollouts: they differ from the rollout value.
    assert results[-1].metrics["target_mean"] != results[-1].metrics["policy_value"]


def test_unknown_mode_is_rejected(small_data):
    cfg = dataclasses.replace(typed_config(*SMALL), mode="maximum")
    with pytest.raises(ValueError, match="mode"):
        loop.run_loop(
            small_data, loop.Settings.of(cfg), env=cartpole.ENV, model=EquationsModel(cartpole.ENV)
        )


def test_on_iteration_gets_each_result_with_the_state_to_continue(small_data):
    calls = []
    results = run(small_data, "mode=max", on_iteration=lambda r, s: calls.append((r, s)))
    assert len(calls) == 3
    for i, (r, s) in enumerate(calls[:-1]):
        assert r is results[i] and r.iteration == i
        assert isinstance(s, loop.LoopState) and s.next_iteration == i + 1
        assert s.m_data is not None and s.m_data.shape == (len(small_data),)
    assert calls[-1][0] is results[-1] and calls[-1][1] is None


@pytest.mark.parametrize(
    ("mode", "warm_start", "backend"),
    [("max", True, "numba"), ("baseline", False, "torch"), ("fqi", True, "numba")],
)
def test_resume_from_a_checkpoint_of_an_interrupted_run(small_data, mode, warm_start, backend):
    overrides = (f"mode={mode}", f"fit.warm_start={warm_start}", f"backend={backend}")
    full = run(small_data, *overrides, "iterations=4")
    states = []
    run(small_data, *overrides, "iterations=4", on_iteration=lambda r, s: states.append(s))
    resumed = run(small_data, *overrides, "iterations=4", resume=states[1])
    assert [r.iteration for r in resumed] == [2, 3]
    for a, b in zip(full[2:], resumed, strict=True):
        assert_same_results(a, b)


def test_last_iteration_hands_no_continuation_state(small_data):
    # Q_{i+1} is not fitted after the last iteration, so there is no state to continue from.
    states = []
    run(small_data, "mode=max", on_iteration=lambda r, s: states.append(s))
    assert states[-1] is None
    assert [s.next_iteration for s in states[:-1]] == [1, 2]


def test_max_mode_learns_to_balance(tmp_path):
    """Max-mode targets learn to balance from 4,000 random transitions in 8 iterations (a random
    policy: ~23 steps), judged over seeds 0-3: one seed's outcome is a draw of the CPU's rounding
    (backend=torch; torch's kernels differ between AVX2 and AVX-512 machines, and on one AVX2
    machine seed 0's best iteration balanced 235 steps by default and 724 with
    ATEN_CPU_CAPABILITY=default), so the claim is about the seeds together."""
    d = data.load_or_collect(cartpole.ENV, tmp_path, 4000, 0)
    best, selected = [], []
    for seed in range(4):
        results = run(
            d, "mode=max", f"seed={seed}", "iterations=8", "fit.patience=10",
            "fit.max_epochs=100", "rollout.horizon=150", "eval.episodes=100", "eval.steps=1000",
            "backend=torch",
        )  # fmt: skip
        lengths = [r.metrics["mean_episode_length"] for r in results]
        values = [r.metrics["policy_value"] for r in results]
        pick = max(range(len(results)), key=lambda i: values[i])  # the design's selection
        best.append(max(lengths))
        selected.append(lengths[pick])
        print(f"seed {seed}: lengths {[round(x, 1) for x in lengths]}, selected iteration {pick}")

    g = torch.Generator().manual_seed(0)
    starts = cartpole.reset_states(100, torch.Generator().manual_seed(0))
    random_len = evaluate(
        lambda s: torch.randint(0, 2, (len(s),), generator=g),
        EquationsModel(cartpole.ENV),
        starts,
        1000,
        success="survive",
    ).mean_episode_length
    print(f"random policy mean length {random_len:.1f}; best {best}; selected {selected}")
    assert random_len < 40
    assert sum(best) / len(best) >= 400  # the best iterations balance for hundreds of steps
    assert max(best) == 1000  # at least one run's best iteration never falls (the cap)
    assert sum(selected) / len(selected) >= 300  # and so does the policy-value selection


@pytest.mark.parametrize("name", ["acrobot", "mountaincar"])
@pytest.mark.parametrize("mode", ["baseline", "max", "fqi"])
def test_loop_runs_on_every_environment_with_all_its_actions(tmp_path_factory, name, mode):
    env = envs.get(name)
    d = data.load_or_collect(env, tmp_path_factory.mktemp(name), 600, 0)
    results = run(d, f"mode={mode}", f"env={name}", "rollout.horizon=40", "eval.steps=60",
                  env=env)  # fmt: skip
    assert len(results) == 3
    for r in results:
        assert r.probe_targets.shape == (env.n_actions, 101)
        assert all(math.isfinite(v) for v in r.metrics.values())
        assert r.q_state["0.weight"].shape == (64, env.state_dim + 1)
        # -1 per step: every value lies in [-(1 + gamma + ... ) , 0]
        assert -50.0 <= r.metrics["policy_value"] <= 0.0
    if mode == "max":
        for a, b in zip(results, results[1:], strict=False):
            assert bool((b.probe_targets >= a.probe_targets).all())


def test_baseline_computes_the_probe_only_where_figure_1_draws_it(small_data):
    """eval.probe_all=false: baseline's probe targets at the analysis's default picks only; max
    mode (its running max) and eval.probe_all=true at every iteration; the rest is unchanged."""
    n = 6
    for k in range(1, 120):
        assert choices.probe_iterations(range(k)) == analysis.probe_iterations(range(k))
    picks = choices.probe_iterations(range(n))
    assert picks == [0, 2, 3, 5]
    cut = run(small_data, "mode=baseline", f"iterations={n}")
    every = run(small_data, "mode=baseline", f"iterations={n}", "eval.probe_all=true")
    assert [r.probe_targets is not None for r in cut] == [i in picks for i in range(n)]
    assert all(r.probe_targets is not None for r in every)
    for a, b in zip(cut, every, strict=True):
        assert untimed(a.metrics) == untimed(b.metrics)
        if a.probe_targets is not None:
            assert torch.equal(a.probe_targets, b.probe_targets)
    assert all(r.probe_targets is not None for r in run(small_data, f"iterations={n}"))  # max


@pytest.mark.parametrize(
    "overrides",
    [
        ("mode=max", "targets.actions=all", "eval.survival=true"),
        ("mode=fqi", "fqi.cql_alpha=0.5", "fqi.double=true"),
        ("mode=baseline", "eval=none"),
    ],
)
def test_every_logged_metric_is_in_the_glossary(small_data, overrides):
    """The docs' metric table and the analysis's column order come from qmax.glossary."""
    from qmax import glossary

    for r in run(small_data, *overrides, "iterations=2"):
        unknown = [name for name in r.metrics if not glossary.known(name)]
        assert not unknown, unknown


def test_the_diagnostics_schedules_thin_the_probe_and_model_survival_and_change_nothing_else(
    small_data,
):
    """eval.probe_every / survival_every / survival_starts: the probe and model_survival at
    iterations 0, k, 2k, .. and the last only, model_survival from the first starts (their count
    logged); every other number, the fit and the data's running max, as without them."""
    n, base = 6, ("mode=max", "iterations=6", "eval.survival=true")
    full = run(small_data, *base)
    thin = run(small_data, *base, "eval.probe_every=4", "eval.survival_every=2",
               "eval.survival_starts=3")  # fmt: skip
    assert loop.loop.scheduled(n, 4) == {0, 4, 5} and loop.loop.scheduled(n, 2) == {0, 2, 4, 5}
    assert loop.loop.scheduled(n, 0) == set() and loop.loop.scheduled(n, 1) == set(range(n))
    assert [r.probe_targets is not None for r in thin] == [i in (0, 4, 5) for i in range(n)]
    assert ["model_survival" in r.metrics for r in thin] == [i in (0, 2, 4, 5) for i in range(n)]
    assert all(r.metrics.get("model_survival_starts", 3.0) == 3.0 for r in thin)
    assert (
        "model_survival_starts" in thin[0].metrics
        and "model_survival_starts" not in full[0].metrics
    )
    diagnostics = ("model_survival", "model_survival_starts")
    for a, b in zip(thin, full, strict=True):
        same = {k: v for k, v in untimed(a.metrics).items() if k not in diagnostics}
        assert same == {k: v for k, v in untimed(b.metrics).items() if k not in diagnostics}
        assert all(torch.equal(a.q_state[k], b.q_state[k]) for k in a.q_state)
    # the probe's running max at 0 is the full run's; at 4 it has seen iterations 0 and 4 only
    assert torch.equal(thin[0].probe_targets, full[0].probe_targets)
    assert bool((thin[4].probe_targets <= full[4].probe_targets).all())
    none = run(small_data, "mode=max", "iterations=2", "eval.probe_every=0")
    assert all(r.probe_targets is None for r in none)
