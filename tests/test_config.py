"""The Hydra configuration: every option of every group composes and validates, the defaults are
the paper's experiment in max mode, every key carries a comment, and bad values fail at start-up
with a message naming the key and the allowed values (in a real `src/main.py` process too, which
then leaves no MLflow run behind)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from qmax.experiment.config import ConfigError, QmaxConfig, as_plain, validate

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
GROUPS = sorted(p.name for p in CONF.iterdir() if p.is_dir())
OPTIONS = [(g, p.stem) for g in GROUPS for p in sorted((CONF / g).glob("*.yaml"))]
LAUNCHERS = ["basic", "joblib", "submitit_local", "submitit_slurm"]
# Options that are only valid beside others (validated before any file is read)
COMPANIONS = {
    ("dataset", "file"): ["dataset.path=data.npz"],
    ("dataset", "minari"): ["dataset.id=cartpole/random-v0"],
    ("dataset", "controller"): ["dataset.controller=builtin:balance"],
    ("env", "none"): ["dataset=file", "dataset.path=data.npz", "dynamics=learned"],
}


@pytest.fixture(scope="module")
def hydra_conf():
    """Hydra initialised on conf/, with the schema and resolver registered as src/main.py does."""
    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(ROOT))
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        yield


def error_text(err: BaseException) -> str:
    """The message of an exception and of everything it was raised from."""
    parts = []
    while err is not None:
        parts.append(str(err))
        err = err.__cause__ or err.__context__
    return "\n".join(parts)


def test_groups_are_the_documented_ones():
    expected = {"mode", "dynamics", "network", "optimizer", "fit", "rollout", "eval", "dataset"}
    assert expected | {"tracking", "experiment"} <= set(GROUPS)
    assert {"paper", "smoke"} <= {o for g, o in OPTIONS if g == "experiment"}
    assert {"baseline", "max", "fqi"} <= {o for g, o in OPTIONS if g == "mode"}


@pytest.mark.parametrize(("group", "option"), OPTIONS, ids=[f"{g}={o}" for g, o in OPTIONS])
def test_every_option_composes_and_validates(hydra_conf, group, option):
    overrides = [f"{group}={option}", *COMPANIONS.get((group, option), [])]
    cfg = compose(config_name="config", overrides=overrides)
    validate(cfg)
    assert as_plain(cfg)["dataset"]["cache_dir"]  # every interpolation resolves
    if group == "mode":
        assert cfg.mode == option
    if group == "dynamics":
        assert cfg.dynamics.name == option


@pytest.mark.parametrize("option", [o for g, o in OPTIONS if g == "mode"])
def test_each_mode_composes_with_the_smoke_bundle(hydra_conf, option):
    cfg = compose(config_name="config", overrides=["experiment=smoke", f"mode={option}"])
    validate(cfg)
    assert cfg.mode == option and cfg.iterations == 3  # the bundle does not reset the mode


def test_sweeps_use_every_local_core_by_default(hydra_conf):
    """`python src/main.py -m ...` runs its jobs in parallel (joblib, all cores, one torch thread
    per job); hydra/launcher=basic stays available."""
    cfg = compose(config_name="config", return_hydra_config=True)
    assert "JoblibLauncher" in cfg.hydra.launcher._target_ and cfg.hydra.launcher.n_jobs == -1
    assert cfg.threads == 1
    basic = compose(
        config_name="config", overrides=["hydra/launcher=basic"], return_hydra_config=True
    )
    assert "BasicLauncher" in basic.hydra.launcher._target_


@pytest.mark.parametrize("launcher", LAUNCHERS)
def test_every_launcher_composes(hydra_conf, launcher):
    cfg = compose(
        config_name="config", overrides=[f"hydra/launcher={launcher}"], return_hydra_config=True
    )
    assert launcher.split("_")[-1] in cfg.hydra.launcher._target_.lower()


def test_defaults_are_the_papers_experiment_in_max_mode(hydra_conf):
    cfg = compose(config_name="config")
    validate(cfg)
    c = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    assert c["mode"] == "max" and c["dynamics"]["name"] == "equations"
    assert c["seed"] == 0 and c["iterations"] == 100 and c["resume"] == "auto"
    assert c["network"] == {
        "hidden": [64], "activation": "relu", "head": "action_input", "normalize": False,
        "average": 1,
    }  # fmt: skip
    assert c["targets"]["actions"] == "data" and c["targets"]["max"] == "pointwise"
    assert c["policy"]["distill"] is False and c["eval"]["select_horizon"] is None
    assert c["variant"] is None
    assert c["optimizer"]["lr"] == 0.01
    assert c["fit"] == {
        "batch_size": 100,
        "val_fraction": 0.3,
        "patience": 50,
        "max_epochs": c["fit"]["max_epochs"],  # the paper leaves the cap open
        "warm_start": True,
    }
    assert c["rollout"] == {"horizon": 500, "gamma": 0.99}
    assert c["eval"]["episodes"] == 1000 and c["eval"]["steps"] == 5000
    assert c["eval"]["probe_points"] == 10000 and c["eval"]["probe_all"] is False
    assert c["env"] == {"name": "cartpole"} and c["tracking"]["experiment"] == "qmax-cartpole"
    assert c["dataset"]["size"] == 20000 and c["dataset"]["seed"] == 0
    assert c["dataset"]["cache_dir"] == str(ROOT / "data" / "cache")
    assert c["tracking"]["uri"] is None and c["tracking"]["experiment"] == "qmax-cartpole"
    # experiment=paper changes nothing
    assert OmegaConf.to_container(
        compose(config_name="config", overrides=["experiment=paper"]), resolve=True
    ) == OmegaConf.to_container(cfg, resolve=True)


_KEY_WITH_VALUE = re.compile(r"^\s*(- )?[\w./@]+:\s*[^\s#]")


@pytest.mark.parametrize(
    "path", sorted(CONF.rglob("*.yaml")), ids=lambda p: str(p.relative_to(CONF))
)
def test_every_key_has_a_comment(path):
    """A key with a value carries a comment on its line or on the line above it."""
    lines = path.read_text().splitlines()
    bare = [
        f"{path.name}:{n + 1}: {line.strip()}"
        for n, line in enumerate(lines)
        if _KEY_WITH_VALUE.match(line)
        and "#" not in line
        and not (n > 0 and lines[n - 1].lstrip().startswith("#"))
    ]
    assert not bare, "keys without a comment:\n" + "\n".join(bare)


# (override, the key the message must name, words of the allowed values)
BAD_RANGES = [
    ("rollout.horizon=0", "rollout.horizon", "integer >= 1"),
    ("rollout.horizon=-5", "rollout.horizon", "integer >= 1"),
    ("rollout.gamma=0", "rollout.gamma", "(0, 1]"),
    ("rollout.gamma=1.5", "rollout.gamma", "(0, 1]"),
    ("rollout.gamma=-0.5", "rollout.gamma", "(0, 1]"),
    ("fit.val_fraction=0", "fit.val_fraction", "(0, 1)"),
    ("fit.val_fraction=1", "fit.val_fraction", "(0, 1)"),
    ("fit.batch_size=0", "fit.batch_size", "integer >= 1"),
    ("fit.patience=0", "fit.patience", "integer >= 1"),
    ("fit.max_epochs=0", "fit.max_epochs", "integer >= 1"),
    ("eval.episodes=0", "eval.episodes", "integer >= 1"),
    ("eval.steps=0", "eval.steps", "integer >= 1"),
    ("eval.probe_points=1", "eval.probe_points", "integer >= 2"),
    ("iterations=0", "iterations", "integer >= 1"),
    ("threads=0", "threads", "integer >= 1"),
    ("seed=-1", "seed", "integer >= 0"),
    ("dataset.seed=-3", "dataset.seed", "integer >= 0"),
    ("eval.seed=-1", "eval.seed", "integer >= 0"),
    ("dataset.size=0", "dataset.size", "integer >= 10"),
    ("optimizer.lr=0", "optimizer.lr", "> 0"),
    ("optimizer.eps=-1e-8", "optimizer.eps", "> 0"),
    ("optimizer.betas=[0.9]", "optimizer.betas", "two numbers in [0, 1)"),
    ("optimizer.betas=[0.9,1.0]", "optimizer.betas", "two numbers in [0, 1)"),
    ("network.hidden=[]", "network.hidden", "non-empty list"),
    ("network.hidden=[64,0]", "network.hidden", "sizes >= 1"),
    ("dynamics.name=pendulum", "dynamics.name", "'equations'"),
    ("tracking.experiment=''", "tracking.experiment", "non-empty"),
]


@pytest.mark.parametrize(("override", "key", "allowed"), BAD_RANGES, ids=[b[0] for b in BAD_RANGES])
def test_a_value_out_of_range_names_key_and_range(hydra_conf, override, key, allowed):
    cfg = compose(config_name="config", overrides=["experiment=smoke", override])
    with pytest.raises(ConfigError) as err:
        validate(cfg)
    lines = [line for line in str(err.value).splitlines() if line.strip().startswith(f"{key}=")]
    assert len(lines) == 1, str(err.value)  # only the bad key is reported, and it is named
    assert allowed in lines[0]


def test_every_problem_is_reported_at_once(hydra_conf):
    bad = ["rollout.horizon=0", "rollout.gamma=2", "fit.val_fraction=1", "eval.episodes=0"]
    with pytest.raises(ConfigError) as err:
        validate(compose(config_name="config", overrides=bad))
    for key in ("rollout.horizon", "rollout.gamma", "fit.val_fraction", "eval.episodes"):
        assert f"{key}=" in str(err.value)


# Wrong types, unknown names and unknown keys: Hydra rejects them while composing, against the
# schema. (override, words the message must contain)
BAD_TYPES = [
    ("mode=foo", ["mode/foo", "baseline", "fqi", "max"]),
    ("dynamics=nope", ["dynamics/nope", "equations"]),
    ("rollout.horizon=abc", ["rollout.horizon", "Integer"]),
    ("rollout.horizon=1.5", ["rollout.horizon", "Integer"]),
    ("iterations=true", ["iterations", "Integer"]),
    ("rollout.gamma=high", ["rollout.gamma", "Float"]),
    ("fit.warm_start=maybe", ["fit.warm_start", "bool"]),
    ("network.activation=sigmoid", ["network.activation", "relu", "tanh"]),
    ("resume=sometimes", ["resume", "auto", "never"]),
    ("network.hidden=64", ["network.hidden"]),
    ("rollout.horizn=3", ["rollout.horizn"]),
]


@pytest.mark.parametrize(("override", "words"), BAD_TYPES, ids=[b[0] for b in BAD_TYPES])
def test_a_wrong_type_or_name_fails_to_compose(hydra_conf, override, words):
    with pytest.raises(Exception) as err:  # noqa: B017 (Hydra's and OmegaConf's errors differ)
        compose(config_name="config", overrides=[override])
    text = error_text(err.value)
    for word in words:
        assert word in text, text


@pytest.mark.parametrize("override", ["+unknown_key=1", "+rollout.horizn=3"])
def test_a_key_appended_with_plus_is_rejected(hydra_conf, override):
    """Hydra's hint "To append to your config use +key" must not turn a typo into a silent no-op."""
    cfg = compose(config_name="config", overrides=[override])
    key = override[1:].split("=")[0]
    with pytest.raises(ConfigError, match=rf"unknown keys\n  {re.escape(key)} \(known here: "):
        validate(cfg)


def test_an_unknown_mode_is_rejected_before_any_work(hydra_conf):
    cfg = compose(config_name="config")
    cfg.mode = "foo"  # e.g. an experiment bundle that sets `mode: foo`
    with pytest.raises(
        ConfigError, match=r"mode='foo' is invalid: must be one of \['baseline', 'max', 'fqi'\]"
    ):
        validate(cfg)


@pytest.mark.slow
def test_bad_values_stop_the_process_before_any_tracking(tmp_path):
    """A real `src/main.py`: non-zero exit, the message on the terminal, no store, no dataset."""
    db = tmp_path / "mlflow.db"
    cache = tmp_path / "cache"
    cmd = [
        sys.executable, "src/main.py", "experiment=smoke",
        "rollout.horizon=0", "rollout.gamma=1.5", "fit.val_fraction=1", "eval.episodes=0",
        f"tracking.uri=sqlite:///{db}", f"dataset.cache_dir={cache}",
        f"hydra.run.dir={tmp_path / 'run'}",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert "rollout.horizon=0 is invalid: must be an integer >= 1" in out
    assert "rollout.gamma=1.5 is invalid: must be a number in (0, 1]" in out
    assert "fit.val_fraction=1.0 is invalid: must be a number in (0, 1)" in out
    assert "eval.episodes=0 is invalid: must be an integer >= 1" in out
    assert not db.exists()  # no store, so no MLflow run
    assert not cache.exists()  # and no dataset collected


def test_env_group_sets_the_environment_and_its_protocol(hydra_conf):
    acro = compose(config_name="config", overrides=["env=acrobot"])
    validate(acro)
    assert acro.env.name == "acrobot" and acro.tracking.experiment == "qmax-acrobot"
    assert acro.rollout.horizon == 500 and acro.eval.steps == 500
    car = compose(config_name="config", overrides=["env=mountaincar"])
    assert car.rollout.horizon == 200 and car.eval.steps == 200
    assert car.tracking.experiment == "qmax-mountaincar"
    # experiment=smoke comes after env: its tiny values win; a command-line value wins over both.
    smoke = compose(config_name="config", overrides=["env=mountaincar", "experiment=smoke"])
    assert smoke.rollout.horizon == 30 and smoke.eval.steps == 200
    mine = compose(config_name="config", overrides=["env=acrobot", "rollout.horizon=77"])
    assert mine.rollout.horizon == 77
    with pytest.raises(Exception, match="cartpole2"):  # not an option of the group: Hydra says so
        compose(config_name="config", overrides=["env=cartpole2"])
    with pytest.raises(Exception, match="env.name=cartpole2") as err:  # nor a value of the enum
        compose(config_name="config", overrides=["env.name=cartpole2"])
    assert (
        "expected one of [cartpole, acrobot, mountaincar, lunarlander, pendulum, "
        "mountaincar_continuous, none]" in error_text(err.value)
    )
    pend = compose(config_name="config", overrides=["env=pendulum"])
    validate(pend)  # a continuous torque, over its grid of candidates
    assert pend.rollout.horizon == 200 and pend.eval.steps == 200
    assert pend.tracking.experiment == "qmax-pendulum"
    lander = compose(config_name="config", overrides=["env=lunarlander"])
    validate(lander)  # its env group chooses the learned model, reward and termination
    assert lander.dynamics.name == "learned" and lander.dynamics.reward == "learned"
    assert lander.eval.steps == 1000 and lander.tracking.experiment == "qmax-lunarlander"


def test_run_names_leave_out_where_results_go():
    from qmax.experiment.config import run_name

    assert run_name([]) == "defaults"
    assert run_name(["seed=3", "mode=baseline", "tracking.uri=sqlite:///x.db"]) == (
        "mode=baseline,seed=3"
    )
    assert run_name(["resume=never", "dataset.cache_dir=/tmp/c", "+tracking.experiment=e"]) == (
        "defaults"
    )
    assert run_name(["dataset.size=100"]) == "dataset.size=100"  # the dataset's size is identity
