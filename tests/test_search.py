"""The hyperparameter search (src/search.py, qmax.experiment.search; Optuna, the search extra):
every trial a real qmax run in a real MLflow store, tagged with its study and trial, scored by
the offline objective read back from the store; the study continues from Optuna's storage
without running a finished trial again, and a search stopped by SIGTERM mid-trial continues that
trial's run to the end; bad spaces are refused before any trial."""

from __future__ import annotations

import signal
import subprocess
import sys

import optuna
import pytest
from mlflow.tracking import MlflowClient

from conftest import ROOT
from qmax.experiment import search
from small_runs import cli

EXPERIMENT = "qmax-cartpole"
SPACE = [
    "--space",
    "optimizer.lr=float:0.002:0.02:log",
    "--space",
    "network.hidden=choice:[16],[32]",
]


def where(tmp) -> list[str]:
    return [f"tracking.uri=sqlite:///{tmp}/mlflow.db", f"dataset.cache_dir={tmp}/cache"]


def storage(tmp) -> str:
    return f"sqlite:///{tmp}/optuna.db"


@pytest.mark.parametrize(
    "item, problem",
    [
        ("optimizer.lr", "expected KEY=float"),
        ("optimizer.lr=uniform:0:1", "expected KEY=float"),
        ("optimizer.lr=float:0.1:0.01", "LOW must be below HIGH"),
        ("optimizer.lr=float:0:1:log", "a log scale needs LOW > 0"),
        ("fit.patience=int:1.5:9", "must be integers"),
        ("network.hidden=choice:[64]", "at least two values"),
    ],
)
def test_a_bad_space_item_is_named(item, problem):
    with pytest.raises(search.SearchError, match=problem):
        search.parse_param(item)


def test_the_space_reads_hydra_values():
    p = search.parse_param("network.hidden=choice:[32],[64, 64],[128]")
    assert p.choices == ("[32]", "[64, 64]", "[128]")
    q = search.parse_param("fit.patience=int:10:100:10")
    assert (q.kind, q.low, q.high, q.step) == ("int", 10, 100, 10)
    assert search.parse_param("optimizer.lr=float:0.001:0.1:log").log


def test_a_search_whose_objective_cannot_compare_its_trials_is_refused(tmp_path):
    argv = ["--study", "s", "--trials", "2", "--storage", storage(tmp_path), "--objective",
            "policy_value", "--space", "rollout.horizon=int:50:100", "--", "experiment=smoke"]  # fmt: skip
    assert cli("search").main(argv) == 2
    argv = ["--study", "s", "--trials", "2", "--storage", storage(tmp_path), "--space",
            "fit.patience=int:5:9", "--", "experiment=smoke", "fit.patience=7"]  # fmt: skip
    assert cli("search").main(argv) == 2
    assert not (tmp_path / "mlflow.db").exists()  # refused before any trial


def trial_runs(tmp, study: str):
    client = MlflowClient(f"sqlite:///{tmp}/mlflow.db")
    exp = client.get_experiment_by_name(EXPERIMENT)
    runs = client.search_runs([exp.experiment_id], filter_string=f"tags.search_study = '{study}'")
    return client, runs


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite", "journal"])
def test_trials_are_runs_scored_offline_and_a_finished_study_is_not_run_again(tmp_path, kind):
    url = storage(tmp_path) if kind == "sqlite" else f"journal:{tmp_path}/trials.jsonl"
    argv = ["--study", "s1", "--trials", "2", "--storage", url, *SPACE,
            "--", "experiment=smoke", *where(tmp_path)]  # fmt: skip
    assert cli("search").main(argv) == 0
    client, runs = trial_runs(tmp_path, "s1")
    assert len(runs) == 2 and {r.data.tags["search_trial"] for r in runs} == {"0", "1"}
    study = optuna.load_study(study_name="s1", storage=search.open_storage(url))
    for t in study.trials:
        (run,) = [r for r in runs if r.info.run_id == t.user_attrs["run_id"]]
        history = client.get_metric_history(run.info.run_id, "policy_value_select")
        assert len(history) == 3 and t.value == max(m.value for m in history)
        assert run.data.params["eval.select_horizon"] == run.data.params["eval.steps"]
        assert run.data.params["eval.select_gamma"] == "1.0"
        assert run.data.params["network.hidden"] == t.params["network.hidden"]
        assert float(run.data.params["optimizer.lr"]) == t.params["optimizer.lr"]
        assert run.data.tags["variant"] == "search-s1"
    assert cli("search").main(argv) == 0  # the study has its 2 trials: nothing runs
    assert len(trial_runs(tmp_path, "s1")[1]) == 2
    assert cli("search").main([*argv[:3], "3", *argv[4:]]) == 0  # one more trial
    assert len(trial_runs(tmp_path, "s1")[1]) == 3


@pytest.mark.slow
def test_a_search_stopped_mid_trial_continues_that_trials_run(tmp_path):
    argv = ["--study", "s2", "--trials", "2", "--storage", storage(tmp_path), *SPACE, "--",
            "experiment=smoke", "iterations=6", "dataset.size=4000", "fit.max_epochs=400",
            "fit.patience=400",
            *where(tmp_path)]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "src/search.py", *argv], cwd=ROOT, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    seen = []
    for line in proc.stdout:  # stop it in trial 1's run, after two of its iterations
        seen.append(line)
        if "search s2: trial 0" in "".join(seen) and "iter   2/5" in line:
            break
    proc.send_signal(signal.SIGTERM)
    out = "".join(seen) + proc.communicate(timeout=120)[0]
    assert proc.returncode == 130, out[-3000:]
    client, runs = trial_runs(tmp_path, "s2")
    assert sorted(r.info.status for r in runs) == ["FINISHED", "KILLED"], out[-3000:]
    killed = [r for r in runs if r.info.status == "KILLED"][0].info.run_id

    assert cli("search").main(argv) == 0
    client, runs = trial_runs(tmp_path, "s2")
    assert len(runs) == 2  # the interrupted trial's run continued: no third run
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert killed in {r.info.run_id for r in runs}
    assert len(client.get_metric_history(killed, "policy_value")) == 6  # each iteration once
    study = optuna.load_study(study_name="s2", storage=storage(tmp_path))
    states = [t.state.name for t in study.trials]
    assert states.count("COMPLETE") == 2 and states.count("FAIL") == 1
    (again,) = [t for t in study.trials if t.user_attrs.get("requeued_from") is not None]
    (first,) = [t for t in study.trials if t.number == again.user_attrs["requeued_from"]]
    assert again.params == first.params and again.user_attrs["run_id"] == killed


def test_a_trial_a_kill_left_running_is_failed_and_asked_again_once(tmp_path):
    study = optuna.create_study(storage=storage(tmp_path), study_name="k")
    trial = study.ask()
    trial.suggest_float("optimizer.lr", 0.001, 0.01)  # its process was SIGKILLed: RUNNING
    assert search.requeue_stale(study) == [0]
    states = [t.state.name for t in study.trials]
    assert states == ["FAIL", "WAITING"]  # failed, and its values first in line
    assert (
        study.trials[1].params == {}
        and study.trials[1].system_attrs["fixed_params"] == trial.params
    )
    assert search.requeue_stale(study) == []  # once


def told(study, lrs):
    for lr in lrs:
        trial = study.ask()
        trial.suggest_float("optimizer.lr", 0.001, 0.01, log=True)
        study.tell(trial, -100.0 * lr)


def test_a_study_copied_into_a_journal_file_continues_from_it(tmp_path, capsys):
    source = storage(tmp_path)
    told(optuna.create_study(storage=source, study_name="c", direction="maximize"), [1, 2, 3])
    journal = f"journal:{tmp_path}/c.jsonl"
    assert cli("search").main(["--study", "c", "--storage", source, "--copy-to", journal]) == 0
    assert "3 trials copied" in capsys.readouterr().out
    lines = (tmp_path / "c.jsonl").read_text().splitlines()
    assert lines and all(line.startswith("{") for line in lines)  # a text file, a JSON line each
    copied = optuna.load_study(study_name="c", storage=search.open_storage(journal))
    original = optuna.load_study(study_name="c", storage=source)
    assert [(t.params, t.value, t.state) for t in copied.trials] == [
        (t.params, t.value, t.state) for t in original.trials
    ]
    told(copied, [4])  # it continues there: a fourth trial beside the three
    again = optuna.load_study(study_name="c", storage=search.open_storage(journal))
    assert len(again.trials) == 4 and again.best_value == -100.0


def test_a_copy_that_would_overwrite_or_has_nothing_to_copy_is_refused(tmp_path, capsys):
    source = storage(tmp_path)
    told(optuna.create_study(storage=source, study_name="c"), [1])
    journal = f"journal:{tmp_path}/c.jsonl"
    assert cli("search").main(["--study", "c", "--trials", "1", "--storage", source,
                               "--copy-to", journal]) == 0  # fmt: skip
    before = (tmp_path / "c.jsonl").read_bytes()
    assert cli("search").main(["--study", "c", "--trials", "1", "--storage", source,
                               "--copy-to", journal]) == 2  # fmt: skip
    assert "already holds a study 'c'" in capsys.readouterr().err
    assert (tmp_path / "c.jsonl").read_bytes() == before  # left as it was
    assert cli("search").main(["--study", "d", "--trials", "1", "--storage", source,
                               "--copy-to", journal]) == 2  # fmt: skip
    assert "no study 'd'" in capsys.readouterr().err
    with pytest.raises(search.SearchError, match="does not exist"):
        search.open_storage(f"journal:{tmp_path}/nowhere/c.jsonl")
    missing = f"sqlite:///{tmp_path}/none.db"
    assert cli("search").main(["--study", "c", "--storage", missing, "--copy-to", journal]) == 2
    assert "nothing to copy" in capsys.readouterr().err
    assert not (tmp_path / "none.db").exists()  # not created empty
    gone = f"journal:{tmp_path}/none.jsonl"
    assert cli("search").main(["--study", "c", "--storage", gone, "--copy-to", source]) == 2
    assert "nothing to copy" in capsys.readouterr().err
    assert not (tmp_path / "none.jsonl").exists()
    with pytest.raises(SystemExit):  # a search needs --trials
        cli("search").main(["--study", "c", "--storage", source])
