"""The analysis module on stores filled by real runs: a real Hydra multirun subprocess into a
temporary SQLite store, the analysis CLI as a subprocess, numbers checked against the metric
histories read straight from MLflow, and every error a person can run into."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from qmax import analysis
from qmax.analysis.figures import _action_style
from small_runs import small_run

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = "qmax-cartpole"
METRICS = ("target_mean", "policy_value", "fit_val_mse", "success_rate")


def _sweep(tmp: Path, *overrides: str) -> tuple[str, str]:
    """A real multirun of src/main.py into ``tmp``; returns (tracking URI, sweep dir). The basic
    launcher (its jobs one after another in this one process): the joblib launcher's worker
    would import torch and MLflow a second time, and the launcher is not what is tested here."""
    uri = f"sqlite:///{tmp}/mlflow.db"
    sweep = tmp / "sweep"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "src" / "main.py"), "-m", "experiment=smoke", *overrides,
         "hydra/launcher=basic", f"tracking.uri={uri}", f"hydra.sweep.dir={sweep}",
         f"dataset.cache_dir={tmp}/cache"],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return uri, str(sweep.resolve())


def _runs(tmp: Path, *jobs: tuple[str, ...]) -> tuple[str, str]:
    """``jobs`` (each its overrides of ``experiment=smoke``) run by ``qmax.experiment.runner`` in this process
    as one sweep's Hydra jobs (``tests/small_runs.py``), into the store and sweep folder of
    :func:`_sweep`: for the tests of the analysis's rules, without a subprocess's start-up (the
    store fixture's sweep is the real multirun). Returns (tracking URI, sweep dir)."""
    uri = f"sqlite:///{tmp}/mlflow.db"
    for num, job in enumerate(jobs):
        small_run(uri, tmp, *job, job=num)
    return uri, str(tmp / "sweep")


def _analyze(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "src" / "analyze.py"), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=180,
    )  # fmt: skip


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """baseline, max x seeds 0, 1 (3 iterations each), analysed once by the CLI."""
    tmp = tmp_path_factory.mktemp("ana")
    uri, sweep = _sweep(tmp, "mode=baseline,max", "seed=0,1", "eval.survival=true")
    out = tmp / "report"
    proc = _analyze("--tracking-uri", uri, "--out", str(out))  # default: the newest sweep
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"uri": uri, "sweep": sweep, "out": out, "tmp": tmp, "stdout": proc.stdout}


def _histories(uri: str, sweep: str) -> dict[str, dict]:
    """run_id -> {"mode", "seed", metric -> {step: value}}, straight from MlflowClient."""
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], f"tags.sweep = '{sweep}'")
    out = {}
    for r in runs:
        if r.data.tags.get("qmax.analysis") == "true":
            continue
        out[r.info.run_id] = {
            "mode": r.data.tags["mode"],
            "seed": int(r.data.tags["seed"]),
            **{
                m: {h.step: h.value for h in client.get_metric_history(r.info.run_id, m)}
                for m in METRICS
            },
        }
    return out


def _avg_rank(a: np.ndarray) -> np.ndarray:
    """1-based average ranks: (# smaller) + (# equal + 1) / 2."""
    return np.array([(a < v).sum() + ((a == v).sum() + 1) / 2 for v in a])


@pytest.mark.slow
def test_report_files_are_valid(store):
    out = store["out"]
    for stem in ("figure1_probe_targets", "figure2_targets_success"):
        png = out / f"{stem}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(png)
        assert img.ndim == 3 and img.shape[0] > 400 and img.shape[1] > 600
        assert img[..., :3].std() > 0.01  # something is drawn
        assert (out / f"{stem}.pdf").read_bytes()[:4] == b"%PDF"
    table = pd.read_csv(out / "iterations.csv")
    assert list(table.columns[:6]) == [
        "run_id",
        "run_name",
        "mode",
        "seed",
        "dynamics",
        "iteration",
    ]
    assert set(METRICS) <= set(table.columns)
    assert len(table) == 4 * 3  # runs x iterations
    assert sorted(table.groupby(["mode", "seed"]).size().to_dict().items()) == [
        (("baseline", 0), 3), (("baseline", 1), 3), (("max", 0), 3), (("max", 1), 3),
    ]  # fmt: skip
    assert table["greedy_changed"].isna().sum() == 4  # not defined at iteration 0
    sel = pd.read_csv(out / "selection.csv")
    assert len(sel) == 4
    summ = pd.read_csv(out / "selection_summary.csv")
    assert list(summ["mode"]) == ["baseline", "max"] and list(summ["runs"]) == [2, 2]
    corr = pd.read_csv(out / "correlations.csv")
    assert {"mode", "x", "n", "pearson", "spearman", "note"} <= set(corr.columns)
    conv = pd.read_csv(out / "convergence.csv")
    assert len(conv) == 4
    summary = (out / "summary.md").read_text()
    # the sweep and the store outside the project are named without their absolute paths
    assert f"Analysis of sweep `…/{Path(store['sweep']).name}`" in summary
    assert "Store: `sqlite:///…/mlflow.db`" in summary
    meta = (out / "selection.json").read_text()
    for text in (summary, meta):
        assert str(store["tmp"]) not in text
    for phrase in ("Policy selection", "selected policy succeeds", "Correlations", "Pearson"):
        assert phrase in summary


def test_report_paths_are_relative_to_the_project():
    from qmax.analysis.report import display_path, display_uri

    assert display_path(f"{ROOT}/multirun/a + {ROOT}/multirun/b") == "multirun/a + multirun/b"
    assert display_path("/elsewhere/multirun/c") == "…/c"
    assert display_uri(f"sqlite:///{ROOT}/mlflow.db") == "sqlite:///mlflow.db"
    assert display_uri("sqlite:////elsewhere/mlflow.db") == "sqlite:///…/mlflow.db"
    assert display_uri("http://host:5000") == "http://host:5000"


@pytest.mark.slow
def test_correlations_equal_direct_computation(store):
    hist = _histories(store["uri"], store["sweep"])
    corr = pd.read_csv(store["out"] / "correlations.csv")
    for mode in ("baseline", "max", "all"):
        runs = [h for h in hist.values() if mode in ("all", h["mode"])]
        for x_name in ("fit_val_mse", "target_mean", "policy_value"):
            xs, ys = [], []
            for h in runs:
                for step, y in h["success_rate"].items():
                    xs.append(h[x_name][step])
                    ys.append(y)
            x, y = np.array(xs), np.array(ys)
            with np.errstate(invalid="ignore", divide="ignore"):
                want_p = np.corrcoef(x, y)[0, 1]
                want_s = np.corrcoef(_avg_rank(x), _avg_rank(y))[0, 1]
            row = corr[(corr["mode"] == mode) & (corr["x"] == x_name)].iloc[0]
            assert row["n"] == len(x) == len(runs) * 3
            np.testing.assert_allclose(row["pearson"], want_p, rtol=1e-9, equal_nan=True)
            np.testing.assert_allclose(row["spearman"], want_s, rtol=1e-9, equal_nan=True)


@pytest.mark.slow
def test_selection_is_argmax_of_policy_value(store):
    hist = _histories(store["uri"], store["sweep"])
    sel = pd.read_csv(store["out"] / "selection.csv").set_index("run_id")
    assert set(sel.index) == set(hist)
    for run_id, h in hist.items():
        steps = sorted(h["policy_value"])
        pv = np.array([h["policy_value"][s] for s in steps])
        succ = np.array([h["success_rate"][s] for s in steps])
        pick = steps[int(np.argmax(pv))]  # np.argmax: the first maximum
        row = sel.loc[run_id]
        assert row["selected_iteration"] == pick
        assert row["selected_success"] == pytest.approx(h["success_rate"][pick])
        assert row["best_success"] == pytest.approx(succ.max())
        assert row["final_success"] == pytest.approx(succ[-1])
        assert bool(row["selected_within"]) == (succ.max() - h["success_rate"][pick] <= 0.01)


@pytest.mark.slow
def test_max_mode_target_mean_never_decreases(store):
    conv = pd.read_csv(store["out"] / "convergence.csv")
    assert (conv.loc[conv["mode"] == "max", "decreases"] == 0).all()
    hist = _histories(store["uri"], store["sweep"])
    for run_id, h in hist.items():
        tm = np.array([h["target_mean"][s] for s in sorted(h["target_mean"])])
        assert conv.set_index("run_id").loc[run_id, "decreases"] == (np.diff(tm) < 0).sum()


@pytest.mark.slow
def test_analysis_run_is_logged_and_excluded(store):
    """The analysis run goes to its own experiment (the training runs' chart view shows training
    curves only), and the two are linked both ways by tags."""
    client = MlflowClient(tracking_uri=store["uri"])
    exp = client.get_experiment_by_name(EXPERIMENT)
    assert not client.search_runs([exp.experiment_id], "tags.`qmax.analysis` = 'true'")
    target = client.get_experiment_by_name(f"{EXPERIMENT}-analysis")
    assert exp.tags["qmax.analysis_experiment"] == f"{EXPERIMENT}-analysis"
    found = client.search_runs([target.experiment_id], "tags.`qmax.analysis` = 'true'")
    assert len(found) == 1
    run = found[0]
    assert run.data.tags["qmax.analysed_experiment"] == EXPERIMENT
    analysed = client.search_runs([exp.experiment_id], f"tags.sweep = '{store['sweep']}'")
    assert {r.data.tags["qmax.last_analysis"] for r in analysed} == {run.info.run_id}
    assert run.data.tags["sweep"] == store["sweep"] and run.info.status == "FINISHED"
    assert run.info.run_id in store["stdout"]
    arts = {a.path for a in client.list_artifacts(run.info.run_id)}
    expected = {p.name for p in store["out"].iterdir()}
    assert expected <= arts and "figure2_targets_success.png" in arts
    assert run.data.metrics["max/runs"] == 2
    # The analysis run is the newest run and carries the sweep tag, but is never data:
    table = analysis.load_runs(store["uri"], EXPERIMENT)
    assert table.attrs["sweep"] == store["sweep"]
    assert run.info.run_id not in set(table["run_id"]) and table["run_id"].nunique() == 4


@pytest.mark.slow
def test_empty_sweep_names_what_was_searched(store):
    with pytest.raises(analysis.NoRunsError) as err:
        analysis.load_runs(store["uri"], EXPERIMENT, sweep="/no/such/sweep")
    msg = str(err.value)
    assert "/no/such/sweep" in msg and store["sweep"] in msg and "available sweeps" in msg
    with pytest.raises(analysis.NoRunsError, match="none matches the filters"):
        analysis.load_runs(store["uri"], EXPERIMENT, filters={"mode": ["fqi"]})


@pytest.mark.slow
def test_missing_metric_names_metric_and_run(store, tmp_path):
    # A copy of the sweep's store (a new SQLite store costs seconds of schema migrations) plus
    # a run made by hand that logged only some metrics.
    shutil.copy(store["tmp"] / "mlflow.db", tmp_path / "mlflow.db")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    exp_id = client.get_experiment_by_name(EXPERIMENT).experiment_id
    tags = {"sweep": "/hand/made", "mode": "max", "seed": "0", "dynamics": "equations"}
    run = client.create_run(exp_id, run_name="by-hand", tags=tags)
    for step in range(3):
        client.log_metric(run.info.run_id, "target_mean", 1.0 + step, step=step)
        client.log_metric(run.info.run_id, "success_rate", 0.5, step=step)
    client.set_terminated(run.info.run_id)
    with pytest.raises(analysis.MissingMetricError) as err:
        analysis.load_runs(uri, EXPERIMENT)  # the newest sweep: the hand-made one
    msg = str(err.value)
    assert "policy_value" in msg and "fit_val_mse" in msg
    assert "by-hand" in msg and run.info.run_id in msg


@pytest.mark.slow
def test_mixed_settings_refused_unless_grouped(tmp_path):
    uri, sweep = _runs(
        tmp_path, *[("mode=max", f"rollout.horizon={h}", "iterations=2") for h in (10, 30)]
    )
    with pytest.raises(analysis.MixedSettingsError) as err:
        analysis.load_runs(uri, EXPERIMENT)
    msg = str(err.value)
    assert "rollout.horizon" in msg and "'10'" in msg and "'30'" in msg
    assert "--group-by rollout.horizon" in msg
    # A filter narrows it to one setting; --group-by compares the settings side by side.
    one = analysis.load_runs(uri, EXPERIMENT, filters={"params.rollout.horizon": ["10"]})
    assert one["run_id"].nunique() == 1
    client = analysis.open_store(uri)
    sel = analysis.select_runs(client, uri, EXPERIMENT, group_by=["rollout.horizon"])
    report = analysis.write_report(client, sel, tmp_path / "report")
    assert sorted(report.table["rollout.horizon"].unique()) == ["10", "30"]
    assert list(report.selection["rollout.horizon"]) == ["10", "30"]
    assert [r.label for r in report.probe_rows] == [
        "max, rollout.horizon=10",
        "max, rollout.horizon=30",
    ]
    assert (tmp_path / "report" / "figure1_probe_targets.png").is_file()
    assert sel.sweep == sweep


@pytest.mark.slow
def test_unreachable_store_is_not_created(tmp_path):
    missing = tmp_path / "absent.db"
    with pytest.raises(analysis.StoreError, match="no database file"):
        analysis.load_runs(f"sqlite:///{missing}", EXPERIMENT)
    assert not missing.exists()
    proc = _analyze("--tracking-uri", f"sqlite:///{missing}", "--no-log")
    assert proc.returncode == 2
    assert "no database file" in proc.stderr and str(missing) in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not missing.exists()


# -- the pure statistics on hand-made tables ------------------------------------------------------
def _table(rows: list[tuple]) -> pd.DataFrame:
    cols = ["run_id", "run_name", "mode", "seed", "dynamics", "iteration", *METRICS]
    return pd.DataFrame(rows, columns=cols)


def test_correlation_undefined_for_constant_input():
    t = _table([("a", "a", "max", 0, "eq", i, 1.0 + i, 1.0, 0.1, 0.0) for i in range(4)])
    corr = analysis.correlations(t)
    row = corr[corr["x"] == "target_mean"].iloc[0]
    assert np.isnan(row["pearson"]) and np.isnan(row["spearman"]) and row["n"] == 4
    assert "success_rate is constant" in row["note"]
    # Spearman with ties: average ranks, by hand.
    x, y = [1.0, 2.0, 2.0, 3.0], [0.0, 0.5, 0.5, 0.25]
    rx, ry = np.array([1, 2.5, 2.5, 4]), np.array([1, 3.5, 3.5, 2])
    assert analysis.spearman(x, y) == pytest.approx(np.corrcoef(rx, ry)[0, 1])
    assert analysis.pearson([1, 2, 3], [2, 4, 6]) == pytest.approx(1.0)


def test_selection_ties_go_to_earliest_iteration():
    pv, succ = [1.0, 3.0, 3.0, 2.0], [0.0, 0.4, 0.9, 1.0]
    t = _table([("r", "r", "max", 0, "eq", i, pv[i], pv[i], 0.1, succ[i]) for i in range(4)])
    sel = analysis.select_policies(t).iloc[0]
    assert sel["selected_iteration"] == 1 and sel["selected_success"] == 0.4
    assert sel["best_success"] == 1.0 and sel["best_iteration"] == 3
    assert sel["final_success"] == 1.0 and not sel["selected_within"]
    assert sel["regret"] == pytest.approx(0.6)


def test_settle_iteration():
    assert analysis.settle_iteration([10.0, 20.0, 20.001, 20.002]) == 1
    assert analysis.settle_iteration([10.0, 10.0, 10.0]) == 0
    assert analysis.settle_iteration([10.0, 11.0, 12.0]) is None  # still rising at the end
    assert analysis.settle_iteration([5.0]) is None
    assert analysis.probe_iterations(range(100)) == [0, 33, 66, 99]
    assert analysis.probe_iterations(range(3)) == [0, 1, 2]


# -- Figure 1 with any number of actions and any probed variable ---------------------------------
def _grid_npz(path: Path, **arrays) -> Path:
    np.savez(path, **arrays)
    return path


@pytest.mark.slow
def test_figure_probe_three_actions(tmp_path):
    values = np.linspace(-2.0, 2.0, 9)
    grid = analysis.ProbeGrid(values, "x", "cart position x (m)", (0, 1, 2),
                              ("push left", "no push", "push right"))  # fmt: skip
    rng = np.random.default_rng(0)
    rows = [
        analysis.ProbeRow(label, f"run-{label}", grid, {i: rng.normal(size=(3, 9)) for i in its})
        for label, its in (("baseline", (0, 2, 4)), ("max", (0, 4)))
    ]
    fig = analysis.figure_probe(rows, seed=7)
    axes = fig.axes
    assert len(axes) == 6 and [ax.get_visible() for ax in axes] == [True] * 5 + [False]
    panels = [(rows[0], i) for i in (0, 2, 4)] + [(rows[1], 0), (rows[1], 4)]
    for ax, (row, it) in zip(axes[:5], panels, strict=True):
        lines = ax.get_lines()
        assert [ln.get_label() for ln in lines] == [
            "action 0 (push left)", "action 1 (no push)", "action 2 (push right)",
        ]  # fmt: skip
        styles = {(ln.get_color(), str(ln.get_linestyle())) for ln in lines}
        assert len({c for c, _ in styles}) == 3 and len({s for _, s in styles}) == 3
        for j, ln in enumerate(lines):  # row j of the targets is action grid.actions[j]
            np.testing.assert_array_equal(ln.get_xdata(), values)
            np.testing.assert_array_equal(ln.get_ydata(), row.targets[it][j])
    assert axes[3].get_xlabel() == "cart position x (m)"
    assert [t.get_text() for t in fig.legends[0].get_texts()] == [
        "action 0 (push left)", "action 1 (no push)", "action 2 (push right)",
    ]  # fmt: skip
    assert "x swept" in fig.get_suptitle() and "seed 7" in fig.get_suptitle()
    png, pdf = analysis.save_figure(fig, tmp_path, "fig1")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and pdf.read_bytes()[:4] == b"%PDF"
    # Many actions: the first 49 get 49 different (colour, line style) pairs.
    styles = [_action_style(j) for j in range(49)]
    assert len({(st["color"], str(st["linestyle"])) for st in styles}) == 49
    assert styles[:2] == [{"color": "#000000", "linestyle": "-"},
                          {"color": "#E69F00", "linestyle": "--"}]  # fmt: skip
    many = analysis.ProbeGrid(values, actions=tuple(range(20)), action_names=("",) * 20)
    fig = analysis.figure_probe([analysis.ProbeRow("max", "r", many, {0: np.zeros((20, 9))})], 0)
    assert fig.axes[0].get_lines()[19].get_label() == "action 19"


def test_probe_grid_old_format_falls_back_to_cartpole():
    old = analysis.ProbeGrid.from_arrays({"theta": np.linspace(-0.2, 0.2, 5),
                                          "actions": np.array([0, 1])})  # fmt: skip
    assert (old.variable, old.label) == ("theta", "pole angle theta (rad)")
    assert old.actions == (0, 1) and old.action_names == ("push left", "push right")
    np.testing.assert_array_equal(old.values, np.linspace(-0.2, 0.2, 5))
    with pytest.raises(analysis.MissingArtifactError, match="neither 'values' nor 'theta'"):
        analysis.ProbeGrid.from_arrays({"actions": np.array([0, 1])})


@pytest.mark.slow
def test_load_probe_reads_new_grid_format(store, tmp_path):
    shutil.copy(store["tmp"] / "mlflow.db", tmp_path / "mlflow.db")  # no schema migrations
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    # A real run of the sweep logged the old format (theta, actions):
    exp = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], f"tags.sweep = '{store['sweep']}'")
    real = next(r for r in runs if not analysis.is_analysis(r))
    grid, targets = analysis.load_probe(client, real.info.run_id, [0, 2])
    assert grid.variable == "theta" and grid.action_names == ("push left", "push right")
    assert sorted(targets) == [0, 2] and targets[0].shape == (2, len(grid.values))
    # A hand-made run with the new format: 3 actions, another variable.
    exp_id = client.create_experiment("probe-format", artifact_location=str(tmp_path / "art"))
    run_id = client.create_run(exp_id).info.run_id
    values = np.linspace(-1.0, 1.0, 7)
    arrays = {"values": values, "variable": np.array("x"), "label": np.array("cart x (m)"),
              "actions": np.array([0, 1, 2], dtype=np.int64),
              "action_names": np.array(["left", "none", "right"])}  # fmt: skip
    client.log_artifact(run_id, str(_grid_npz(tmp_path / "grid.npz", **arrays)), "probe")
    want = {i: np.arange(21.0).reshape(3, 7) + i for i in (0, 5)}
    for i, y in want.items():
        client.log_artifact(
            run_id, str(_grid_npz(tmp_path / f"probe_iter_{i:03d}.npz", targets=y)), "probe"
        )
    grid, targets = analysis.load_probe(client, run_id, [0, 5])
    assert (grid.variable, grid.label) == ("x", "cart x (m)")
    assert grid.actions == (0, 1, 2) and grid.action_names == ("left", "none", "right")
    assert isinstance(grid.variable, str) and isinstance(grid.action_names[0], str)
    np.testing.assert_array_equal(grid.values, values)
    for i in want:
        np.testing.assert_array_equal(targets[i], want[i])
    with pytest.raises(analysis.MissingArtifactError, match="probe_iter_001"):
        analysis.load_probe(client, run_id, [1])
    client.log_artifact(  # targets whose shape does not match the grid
        run_id, str(_grid_npz(tmp_path / "probe_iter_002.npz", targets=np.zeros((2, 7)))), "probe"
    )
    with pytest.raises(analysis.AnalysisError, match=r"shape \(2, 7\).*3 actions"):
        analysis.load_probe(client, run_id, [2])


# -- the CLI's default experiment ----------------------------------------------------------------
@pytest.mark.slow
def test_default_experiment_plain_and_interpolated(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("analyze_cli", ROOT / "src" / "analyze.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    assert cli._default_experiment() == "qmax-cartpole"  # the project's conf/tracking/local.yaml
    plain = tmp_path / "plain.yaml"
    plain.write_text("uri: null\nexperiment: my-experiment  # a plain name\n")
    assert cli._default_experiment("acrobot", plain) == "my-experiment"
    interp = tmp_path / "interp.yaml"
    interp.write_text("uri: null\nexperiment: qmax-${env.name}  # the env group's name\n")
    assert cli._default_experiment(path=interp) == "qmax-cartpole"
    assert cli._default_experiment("acrobot", interp) == "qmax-acrobot"
    bad = tmp_path / "bad.yaml"
    bad.write_text("experiment: qmax-${dataset.name}\n")
    with pytest.raises(analysis.AnalysisError, match="pass --experiment"):
        cli._default_experiment("acrobot", bad)
    assert cli.parser().parse_args([]).env == "cartpole"
    assert cli.parser().parse_args(["--env", "acrobot"]).env == "acrobot"


@pytest.mark.slow
def test_group_by_variant_allows_the_settings_each_variant_fixes(tmp_path):
    uri, sweep = _runs(
        tmp_path,
        ("mode=max", "variant=short", "rollout.horizon=10", "iterations=2"),
        ("mode=max", "variant=long", "rollout.horizon=30", "iterations=2"),
    )
    client = analysis.open_store(uri)
    runs = client.search_runs([client.get_experiment_by_name(EXPERIMENT).experiment_id])
    assert sorted(r.data.tags["variant"] for r in runs) == ["long", "short"]
    with pytest.raises(analysis.MixedSettingsError, match="variant"):
        analysis.select_runs(client, uri, EXPERIMENT, sweep)
    sel = analysis.select_runs(client, uri, EXPERIMENT, sweep, group_by=["variant"])
    report = analysis.write_report(client, sel, tmp_path / "report")
    assert sorted(report.selection["variant"]) == ["long", "short"]
    # A setting that varies within a variant is still refused, named.
    _runs(tmp_path, ("mode=max", "variant=short", "rollout.horizon=20", "iterations=2"))
    with pytest.raises(analysis.MixedSettingsError, match="rollout.horizon"):
        analysis.select_runs(client, uri, EXPERIMENT, sweep, group_by=["variant"])


@pytest.mark.slow
def test_a_sweep_with_no_runs_among_several_is_refused_by_name(tmp_path):
    uri, sweep = _runs(tmp_path, ("mode=max", "iterations=2"))
    client = analysis.open_store(uri)
    assert len(analysis.select_runs(client, uri, EXPERIMENT, [sweep]).runs) == 1
    typo = sweep + "-typo"
    with pytest.raises(analysis.NoRunsError, match=re.escape(f"no runs in sweep '{typo}'")) as err:
        analysis.select_runs(client, uri, EXPERIMENT, [sweep, typo])
    assert sweep in str(err.value)  # the store's sweeps are listed


def test_reliability_counts_working_policies_by_hand():
    # Two max runs, 4 iterations each; success >= 0.99 counts as a working policy.
    rows = []
    for run, succ, pv in (
        ("a", [0.0, 1.0, 0.995, 0.5], [10.0, 30.0, 20.0, 25.0]),  # selects it. 1 (1.0)
        ("b", [0.0, 0.2, 0.98, 0.0], [10.0, 12.0, 11.0, 13.0]),  # selects it. 3 (0.0)
    ):
        for i in range(4):
            rows.append({"run_id": run, "run_name": run, "mode": "max", "seed": run,
                         "dynamics": "equations", "iteration": i, "success_rate": succ[i],
                         "policy_value": pv[i], "target_mean": pv[i] + 5.0 + i,
                         "action_gap_median": 0.5, "time_iteration_s": 1.0})  # fmt: skip
    table = pd.DataFrame(rows)
    sel = analysis.select_policies(table)
    rel = analysis.reliability(table, sel)
    (row,) = rel.to_dict("records")
    assert row["runs"] == 2 and row["selected_works"] == 1 and row["best_works"] == 1
    assert row["final_works"] == 0  # the final iterations: 0.5 and 0.0
    assert row["iterations_working_mean"] == pytest.approx((2 / 4 + 0 / 4) / 2)
    assert row["final_gap_mean"] == pytest.approx(8.0)  # target - value at iteration 3: 5 + 3
    assert row["selected_success_mean"] == pytest.approx(0.5)


@pytest.mark.slow
def test_select_by_model_survival(store, tmp_path):
    out = tmp_path / "by_survival"
    proc = _analyze("--tracking-uri", store["uri"], "--out", str(out), "--no-log",
                    "--select-by", "model_survival")  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    sel = pd.read_csv(out / "selection.csv")
    table = pd.read_csv(out / "iterations.csv")
    assert set(sel["selected_by"]) == {"model_survival"}
    for row in sel.itertuples():
        run = table[table["run_id"] == row.run_id].sort_values("iteration")
        first_best = run.loc[run["model_survival"].idxmax(), "iteration"]
        assert row.selected_iteration == first_best
    assert "## Policy selection (by `model_survival`)" in (out / "summary.md").read_text()
    assert json.loads((out / "selection.json").read_text())["select_by"] == "model_survival"
    # the default stays the paper's
    default = pd.read_csv(store["out"] / "selection.csv")
    assert set(default["selected_by"]) == {"policy_value"}


@pytest.mark.slow
def test_select_by_policy_value_select(tmp_path):
    """--select-by policy_value_select: each run's first iteration of the highest value at the
    selection's own horizon, and the summary says which rule selected."""
    uri, sweep = _runs(
        tmp_path, ("mode=max", "eval.select_horizon=7"), ("mode=baseline", "eval.select_horizon=7")
    )
    out = tmp_path / "by_select"
    proc = _analyze("--tracking-uri", uri, "--sweep", sweep, "--out", str(out), "--no-log",
                    "--select-by", "policy_value_select")  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    sel = pd.read_csv(out / "selection.csv")
    table = pd.read_csv(out / "iterations.csv")
    assert len(sel) == 2 and set(sel["selected_by"]) == {"policy_value_select"}
    for row in sel.itertuples():
        run = table[table["run_id"] == row.run_id].sort_values("iteration")
        assert row.selected_iteration == run.loc[run["policy_value_select"].idxmax(), "iteration"]
    summary = (out / "summary.md").read_text()
    assert "## Policy selection (by `policy_value_select`)" in summary
    assert "`eval.select_horizon`" in summary


@pytest.mark.slow
def test_select_by_model_survival_without_it_says_how_to_log_it(store):
    table = analysis.load_runs(store["uri"], EXPERIMENT).drop(columns="model_survival")
    with pytest.raises(analysis.MissingMetricError, match="eval.survival=true"):
        analysis.select_policies(table, by="model_survival")


def test_model_quality_by_hand():
    """Two learned runs of 3 iterations: the errors logged once, the selected iteration's
    K-step error and optimism, the mean absolute optimism; equations runs have none."""
    rows = []
    for run, pv, true, kstep in (
        ("a", [10.0, 30.0, 20.0], [11.0, 27.0, 20.5], [0.1, 0.2, 0.3]),  # selects it. 1
        ("b", [10.0, 12.0, 14.0], [10.0, 13.0, 13.0], [0.4, 0.5, 0.6]),  # selects it. 2
    ):
        for i in range(3):
            rows.append({"run_id": run, "run_name": run, "mode": "max", "seed": run,
                         "dynamics": "learned", "iteration": i, "success_rate": 1.0,
                         "policy_value": pv[i], "policy_value_true": true[i],
                         "model_kstep_greedy_rmse_x": kstep[i],
                         "model_val_nmse_x": (1e-6 if run == "a" else 3e-6) if i == 0 else np.nan,
                         "model_kstep_random_rmse_x": (0.2 if run == "a" else 0.4) if i == 0
                         else np.nan})  # fmt: skip
    table = pd.DataFrame(rows)
    sel = analysis.select_policies(table)
    (row,) = analysis.model_quality(table, sel).to_dict("records")
    assert row["runs"] == 2
    assert row["model_val_nmse_x"] == pytest.approx(2e-6)
    assert row["model_kstep_random_rmse_x"] == pytest.approx(0.3)
    assert row["selected_model_kstep_greedy_rmse_x"] == pytest.approx((0.2 + 0.6) / 2)
    assert row["selected_optimism_mean"] == pytest.approx((3.0 + 1.0) / 2)  # 30 - 27, 14 - 13
    assert row["selected_optimism_std"] == pytest.approx(np.std([3.0, 1.0], ddof=1))
    assert row["abs_optimism_mean"] == pytest.approx(((1 + 3 + 0.5) / 3 + (0 + 1 + 1) / 3) / 2)
    equations = table.drop(columns=[c for c in table if c.startswith("model_")])
    assert analysis.model_quality(equations, sel).empty
