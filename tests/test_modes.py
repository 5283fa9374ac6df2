"""The target modes as a table: the table names exactly qmax.choices.MODES, each entry's targets
are the mode's equation, and a new mode is one entry, one config file and its name in
qmax.choices (shown by adding one here, running it end to end, and taking it away)."""

import shutil

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from conftest import CONF, compose_in, register
from qmax import choices, loop
from qmax.data import Transitions
from qmax.envs import cartpole
from qmax.experiment import config
from qmax.loop import modes
from qmax.method import targets
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel

SMALL = (
    "fit.patience=5", "fit.max_epochs=30", "rollout.horizon=30", "eval.episodes=20",
    "eval.steps=200", "eval.probe_points=51", "iterations=3",
)  # fmt: skip


def test_the_table_names_the_modes_of_the_config():
    assert tuple(modes.MODES) == choices.MODES
    assert {p.stem for p in (CONF / "mode").glob("*.yaml")} == set(choices.MODES)
    with pytest.raises(ValueError, match="mode must be one of"):
        modes.get("nope")


def tiny_transitions() -> Transitions:
    s = torch.zeros(3, 4, dtype=torch.float64)
    return Transitions(
        s_t=s, a_t=torch.tensor([0, 1, 0]), r_t=torch.tensor([1.0, 0.5, 0.25], dtype=torch.float64),
        s_tp1=s, terminal_t=torch.tensor([False, False, True]),
    )  # fmt: skip


def test_each_entry_computes_its_equation():
    tr, gamma = tiny_transitions(), 0.5
    v = torch.tensor([2.0, 4.0, 8.0], dtype=torch.float64)
    net = QNetwork((4,), "relu", torch.Generator().manual_seed(0), state_dim=4, n_actions=2)
    boot = modes.Bootstrap(a=net, b=None, clip=None, running_max=False)
    y, running = modes.MODES["baseline"].targets(tr, v, None, boot, gamma)
    assert y.tolist() == [2.0, 2.5, 0.25] and running is None  # r + gamma v; terminal: r
    m_prev = torch.tensor([3.0, 1.0, 0.0], dtype=torch.float64)
    y, running = modes.MODES["max"].targets(tr, v, m_prev, boot, gamma)
    assert running.tolist() == [3.0, 4.0, 8.0] and y.tolist() == [2.5, 2.5, 0.25]
    y, _ = modes.MODES["fqi"].targets(tr, None, None, boot, gamma)
    q_max = net.q_values(tr.s_tp1).double().amax(1)
    assert torch.equal(y, targets.fqi_target(tr.r_t, q_max, tr.terminal_t, gamma))
    assert modes.max_floor(m_prev, torch.tensor([1])).tolist() == [3.0, -float("inf"), 0.0]
    assert modes.MODES["baseline"].floor(m_prev, None) is None


def halved_targets(tr, v, running, boot, gamma):
    """A test mode: ``y = r_t + gamma v_i / 2`` (terminal: ``r_t``)."""
    return targets.bootstrap(tr.r_t, v / 2, tr.terminal_t, gamma), None


def test_a_new_mode_is_an_entry_a_config_file_and_its_name(tmp_path, monkeypatch):
    """The three places of the extending page's checklist, and nothing else: the loop, the
    schema's validation and the probe logic take the new mode as they find it."""
    conf = tmp_path / "conf"
    shutil.copytree(CONF, conf)
    (conf / "mode" / "halved.yaml").write_text("# @package _global_\nmode: halved  # a test\n")
    monkeypatch.setattr(choices, "MODES", (*choices.MODES, "halved"))
    entry = modes.Mode(halved_targets, probe_every_iteration=False, probe_rollouts=True)
    monkeypatch.setitem(modes.MODES, "halved", entry)
    register()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = config.typed(compose(config_name="config", overrides=["mode=halved", *SMALL]))
        base = config.typed(compose(config_name="config", overrides=["mode=baseline", *SMALL]))
    GlobalHydra.instance().clear()
    d = cartpole_data(tmp_path)
    model = EquationsModel(cartpole.ENV)
    got = loop.run_loop(d, loop.Settings.of(cfg), env=cartpole.ENV, model=model)
    ref = loop.run_loop(d, loop.Settings.of(base), env=cartpole.ENV, model=model)
    # Q_0 (fitted to the rewards) is the same: iteration 0's policy value too; the targets are
    # r + gamma v / 2, below the baseline's r + gamma v wherever v > 0
    assert got[0].metrics["policy_value"] == ref[0].metrics["policy_value"]
    assert got[0].metrics["target_mean"] < ref[0].metrics["target_mean"]
    assert [r.probe_targets is not None for r in got] == [True, True, True]  # Figure 1's picks
    monkeypatch.undo()  # taken away again: the config rejects it
    with pytest.raises(config.ConfigError, match="mode='halved' is invalid"):
        config.validate(compose_in(conf, "mode=halved"))


def cartpole_data(tmp_path) -> Transitions:
    from qmax import data

    return data.load_or_collect(cartpole.ENV, tmp_path / "data", 600, 0)
