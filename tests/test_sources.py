"""The dataset sources and the rollout models as tables (qmax.data.sources, qmax.models.builders):
each names exactly the config's choices, and a new source is a row, a config file and its name
in qmax.choices (shown by adding one here, running it end to end into a real MLflow store, and
taking it away). And a run's record: its dataset as an MLflow dataset input, its selection
summary as the run's description."""

import shutil

import pytest
import torch
from mlflow.tracking import MlflowClient

from conftest import CONF, compose_in, register
from qmax import choices, envs
from qmax.data import sources
from qmax.data.transitions import load_or_collect
from qmax.experiment import config, runner
from qmax.experiment.summary import summarise
from qmax.models import builders

SMALL = (
    "experiment=smoke", "iterations=2", "dataset.size=300", "eval.episodes=5", "eval.steps=50",
    "rollout.horizon=10", "eval.probe_points=11",
)  # fmt: skip


def test_the_tables_name_exactly_the_choices():
    assert tuple(sources.SOURCES) == choices.DATASETS
    assert tuple(builders.MODELS) == choices.DYNAMICS


def reversed_source(req: sources.Request) -> sources.Prepared:
    """A test source: the random policy's transitions, last first."""
    env, ds = envs.get(req.env), req.dataset

    def load():
        data = load_or_collect(env, ds.cache_dir, ds.size, ds.seed)
        return data.subset(torch.arange(len(data) - 1, -1, -1))

    tags = {"dataset_order": "reversed"}
    return sources.Prepared(env, load, digest="reversed", tags=tags, source=str(ds.cache_dir))


def test_a_new_data_source_is_an_entry_a_config_file_and_its_name(tmp_path, monkeypatch):
    """The three places of the extending page's checklist, and nothing else: the schema, the
    runner and the loop take the new source as they find it."""
    conf = tmp_path / "conf"
    shutil.copytree(CONF, conf)
    (conf / "dataset" / "reversed.yaml").write_text(
        "name: reversed  # a test source\nsize: 20000\nseed: 0\n"
        "cache_dir: ${project_root:}/data/cache\n"
    )
    monkeypatch.setattr(choices, "DATASETS", (*choices.DATASETS, "reversed"))
    monkeypatch.setitem(sources.SOURCES, "reversed", reversed_source)
    register()
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    where = (f"tracking.uri={uri}", f"dataset.cache_dir={tmp_path / 'cache'}")
    cfg = compose_in(conf, "dataset=reversed", *SMALL, *where)
    run_id = runner.run(cfg, runner.JobInfo(name="reversed", sweep_dir=str(tmp_path / "sweep")))
    run = MlflowClient(uri).get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["dataset"] == "reversed" and run.data.tags["dataset_order"] == "reversed"
    (inp,) = run.inputs.dataset_inputs
    assert inp.dataset.name == "cartpole reversed (300 transitions)"
    # the same transitions in the paper's order are another dataset: another digest and key
    ref_id = runner.run(
        compose_in(conf, "dataset=random_policy", *SMALL, *where), runner.JobInfo(name="random")
    )
    ref = MlflowClient(uri).get_run(ref_id)
    assert ref.inputs.dataset_inputs[0].dataset.digest != inp.dataset.digest
    assert ref.data.tags["run_key"] != run.data.tags["run_key"]
    monkeypatch.undo()  # taken away again: the config rejects it
    with pytest.raises(config.ConfigError, match="dataset.name='reversed' is invalid"):
        config.validate(compose_in(conf, "dataset=reversed"))


def test_a_run_ends_with_its_selection_summary(tmp_path, caplog):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    register()
    cfg = compose_in(CONF, *SMALL, "iterations=3", f"tracking.uri={uri}",
                     f"dataset.cache_dir={tmp_path / 'cache'}")  # fmt: skip
    with caplog.at_level("INFO", logger="qmax.experiment.runner"):
        run_id = runner.run(cfg, runner.JobInfo(name="summary"))
    client = MlflowClient(uri)
    pv = {m.step: m.value for m in client.get_metric_history(run_id, "policy_value")}
    sr = {m.step: m.value for m in client.get_metric_history(run_id, "success_rate")}
    best = max(pv, key=lambda i: (pv[i], -i))
    line = (
        f"selected iteration {best} (highest policy_value {pv[best]:.3f}): success "
        f"{sr[best]:.3f}; final iteration 2: success {sr[2]:.3f}"
    )
    last = [r.getMessage() for r in caplog.records if r.name == "qmax.experiment.runner"][-1]
    assert last.startswith("finished summary: " + line) and run_id in last  # the run's last line
    note = client.get_run(run_id).data.tags["mlflow.note.content"]
    assert line in note and run_id in note  # the UI address ends it


def test_the_summary_picks_the_earliest_best_and_falls_back_to_model_survival():
    h = {"policy_value": {0: 1.0, 1: 3.0, 2: 3.0, 3: 2.0}, "model_survival": {1: 0.5, 3: 0.25}}
    s = summarise(h)
    assert (s.selected, s.policy_value, s.score_name, s.selected_score) == (
        1, 3.0, "model_survival", 0.5,
    )  # fmt: skip
    assert (s.final, s.final_score) == (3, 0.25)
    assert "model_survival 0.500" in s.line()
    assert summarise({"policy_value": {}}) is None
    bare = summarise({"policy_value": {0: 2.0, 1: 1.0}})  # neither a simulator nor survival
    assert bare.line() == "selected iteration 0 (highest policy_value 2.000); final iteration 1"
