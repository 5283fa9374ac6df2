"""The exported controller (src/export.py, qmax.interop.export) on real runs in a SQLite store of the
test's own: the TorchScript file alone (no qmax import) plays Gymnasium's CartPole-v1 exactly as
the project's evaluator plays the run's policy; on acrobot and on a normalised, averaged tanh
network its actions are QNetwork.greedy's; and every error stops before a file is written."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from qmax import analysis, envs
from qmax.interop import export
from qmax.method.evaluate import episode_lengths
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel
from small_runs import cli, small_run

EXPERIMENT = "qmax-cartpole"
SEEDS = list(range(8))  # Gymnasium reset seeds of the episodes
CAP = 500  # steps per episode (CartPole-v1's time limit)

# Runs in a fresh interpreter: only torch, gymnasium and numpy; reports whether qmax got imported.
PLAY = r"""
import json, sys
import gymnasium as gym, numpy as np, torch
torch.set_num_threads(1)
path, seeds, cap = sys.argv[1], json.loads(sys.argv[2]), int(sys.argv[3])
extra = {"qmax.json": ""}
policy = torch.jit.load(path, _extra_files=extra)
games = [gym.make("CartPole-v1") for _ in seeds]
obs = [g.reset(seed=s)[0] for g, s in zip(games, seeds)]
lengths, alive = [cap] * len(seeds), list(range(len(seeds)))
for t in range(1, cap + 1):  # all live episodes as one batch, as the evaluator runs them
    actions = policy(torch.from_numpy(np.stack([obs[i] for i in alive])))
    assert actions.dtype == torch.int64 and actions.shape == (len(alive),)
    still = []
    for i, a in zip(alive, actions.tolist()):
        obs[i], _, terminated, _, _ = games[i].step(a)
        if terminated:
            lengths[i] = t
        else:
            still.append(i)
    alive = still
    if not alive:
        break
print(json.dumps({
    "lengths": lengths,
    "qmax_imported": any(m.split(".")[0] == "qmax" for m in sys.modules),
    "meta": json.loads(extra["qmax.json"]),
}))
"""


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    uri = f"sqlite:///{tmp}/mlflow.db"
    return {"uri": uri, "tmp": tmp, "run_id": small_run(uri, tmp, "mode=max")}


def network_of(
    state: dict, activation: str, state_dim: int, n_actions: int, head: str = "action_input"
) -> QNetwork:
    """A checkpoint as the project's own network (one hidden layer, its width from the shapes)."""
    hidden = (state["0.weight"].shape[0],)
    net = QNetwork(
        hidden, activation, torch.Generator(), state_dim=state_dim, n_actions=n_actions, head=head
    )
    net.load_state_dict(state)
    return net


def cartpole_states(n: int) -> torch.Tensor:
    """``n`` seeded states spread over cart-pole's non-terminal box (n, 4) float64."""
    g = torch.Generator().manual_seed(0)
    box = torch.tensor([2.4, 2.0, 0.21, 2.0], dtype=torch.float64)
    return (torch.rand(n, 4, generator=g, dtype=torch.float64) * 2 - 1) * box


@pytest.mark.slow
def test_exported_controller_plays_cartpole_like_the_evaluator(store, tmp_path):
    out = tmp_path / "controller.pt"
    export_cli = cli("export")
    assert (
        export_cli.main([store["run_id"], "--out", str(out), "--tracking-uri", store["uri"]]) == 0
    )
    proc = subprocess.run(
        [sys.executable, "-c", PLAY, str(out), json.dumps(SEEDS), str(CAP)],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    played = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not played["qmax_imported"]

    # The iteration is the analysis's selection: the highest policy_value, ties to the earliest.
    client = analysis.open_store(store["uri"])
    sel = analysis.select_runs(client, store["uri"], EXPERIMENT, str(store["tmp"] / "sweep"))
    picks = analysis.select_policies(analysis.iteration_table(client, sel))
    meta = played["meta"]
    assert meta["iteration"] == int(picks["selected_iteration"].iloc[0])
    assert meta["selection"].startswith("selected: highest policy_value")

    env = envs.get("cartpole")
    starts = []
    for s in SEEDS:
        game = gym.make("CartPole-v1")
        game.reset(seed=s)
        starts.append(env.get_state(game.unwrapped))
    state = export.load_checkpoint(client, store["run_id"], meta["iteration"])
    net = network_of(state, "relu", env.state_dim, env.n_actions)
    lengths, _ = episode_lengths(
        net.greedy, EquationsModel(env), torch.tensor(np.stack(starts)), CAP
    )
    assert played["lengths"] == lengths.tolist()


@pytest.mark.slow
def test_explicit_iteration_and_metadata(store, tmp_path):
    out = tmp_path / "c1.pt"
    export_cli = cli("export")
    argv = [store["run_id"], "--iteration", "1", "--out", str(out), "--tracking-uri", store["uri"]]
    assert export_cli.main(argv) == 0
    meta = export.load_metadata(out)
    run = analysis.open_store(store["uri"]).get_run(store["run_id"])
    assert meta["run_id"] == store["run_id"] and meta["experiment"] == EXPERIMENT
    assert meta["env"] == "cartpole" and meta["observation"] == "identity"
    assert (meta["iteration"], meta["selection"]) == (1, "explicit iteration")
    assert meta["run_key"] == run.data.tags["run_key"]
    assert meta["code_version"] == run.data.tags["code_version"]
    assert (meta["obs_dim"], meta["n_actions"]) == (4, 2)
    assert meta["action_names"] == ["push left", "push right"]
    module = torch.jit.load(str(out))
    assert isinstance(module, torch.jit.ScriptModule)
    assert (module.iteration, module.env, module.run_id) == (1, "cartpole", store["run_id"])
    assert list(module.action_names) == ["push left", "push right"]
    with pytest.raises(Exception, match=r"shape \(B, 4\)"):
        module(torch.zeros(3, 5))


def _obs_and_states(gym_id: str, env, seeds, steps: int):
    """Observations (N, obs_dim) float32 and internal states (N, d) float64 along random-action
    trajectories from Gymnasium resets."""
    rng = np.random.default_rng(0)
    obs, states = [], []
    for s in seeds:
        game = gym.make(gym_id)
        o, _ = game.reset(seed=s)
        for _ in range(steps):
            obs.append(o)
            states.append(env.get_state(game.unwrapped))
            o, _, terminated, truncated, _ = game.step(int(rng.integers(env.n_actions)))
            if terminated or truncated:
                break
    return torch.from_numpy(np.stack(obs)), torch.from_numpy(np.stack(states))


@pytest.mark.slow
def test_acrobot_controller_is_greedy_on_the_internal_states(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    run_id = small_run(uri, tmp_path, "env=acrobot", "iterations=2")
    client = analysis.open_store(uri)
    out = export.save(
        export.script(export.from_run(client, run_id, 1)), tmp_path / "acrobot.pt", {}
    )
    module = torch.jit.load(str(out))
    env = envs.get("acrobot")
    assert env.observation == "acrobot" and module.obs_dim == 6
    obs, states = _obs_and_states("Acrobot-v1", env, range(4), 80)
    assert obs.dtype == torch.float32 and obs.shape == (len(states), 6)

    converted = module.states(obs)
    assert converted.dtype == torch.float32 and converted.shape == (len(states), 4)
    angle_err = torch.remainder(converted[:, :2].double() - states[:, :2] + math.pi, 2 * math.pi)
    assert (angle_err - math.pi).abs().max() < 1e-6
    assert torch.equal(converted[:, 2:], states[:, 2:].float())  # velocities: float32 as they are

    net = network_of(export.load_checkpoint(client, run_id, 1), "relu", 4, 3)
    actions = module(obs)
    assert torch.equal(actions, net.greedy(converted))
    assert torch.equal(actions, net.greedy(states))
    assert torch.equal(module.q_values(converted), net.q_values(converted))


@pytest.mark.slow
def test_normalized_averaged_tanh_network(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    overrides = ("network.normalize=true", "network.average=2", "network.activation=tanh")
    run_id = small_run(uri, tmp_path, "mode=max", *overrides)
    client = analysis.open_store(uri)
    state = export.load_checkpoint(client, run_id, 2)
    assert "normalizer.shift" in state and state["0.weight"].shape == (128, 5)  # 2 x 64 hidden
    module = export.script(export.from_run(client, run_id, 2))
    net = network_of(state, "tanh", 4, 2)
    assert net.normalizer is not None
    s = cartpole_states(4000)
    obs = s.float()  # what Gymnasium observes: the state as float32
    assert torch.equal(module.q_values(obs), net.q_values(s))
    actions = module(obs)
    assert torch.equal(actions, net.greedy(s))
    assert 0 < int(actions.sum()) < len(actions)  # both actions occur: the test can tell them apart


@pytest.mark.slow
def test_per_action_head_normalized(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    overrides = ("network.head=per_action", "network.normalize=true", "targets.actions=all")
    run_id = small_run(uri, tmp_path, "mode=max", *overrides)
    client = analysis.open_store(uri)
    state = export.load_checkpoint(client, run_id, 2)
    assert state["0.weight"].shape == (64, 4) and state["2.weight"].shape == (2, 64)  # s -> A
    module = export.script(export.from_run(client, run_id, 2))
    assert module.per_action
    net = network_of(state, "relu", 4, 2, head="per_action")
    s = cartpole_states(4000)
    assert torch.equal(module.q_values(s.float()), net.q_values(s))
    actions = module(s.float())
    assert torch.equal(actions, net.greedy(s))
    assert 0 < int(actions.sum()) < len(actions)


def test_info_from_run_sizes_from_tags_or_registry():
    params = {"env.name": "none", "network.activation": "relu"}
    info = export.info_from_run(params, {"state_dim": "3", "n_actions": "4"}, "r")
    assert (info.observation, info.state_dim, info.obs_dim, info.n_actions) == ("identity", 3, 3, 4)
    assert info.action_names == ("a0", "a1", "a2", "a3")
    with pytest.raises(export.ControllerError, match="needs the tags state_dim and n_actions"):
        export.info_from_run(params, {}, "r")
    old = export.info_from_run({"network.activation": "tanh"}, {"env": "acrobot"}, "r")
    assert (old.env, old.observation, old.state_dim, old.obs_dim, old.n_actions) == (
        "acrobot", "acrobot", 4, 6, 3,
    )  # fmt: skip
    with pytest.raises(export.ControllerError, match="unknown env 'cartpole2'"):
        export.info_from_run({"env.name": "cartpole2", "network.activation": "relu"}, {}, "r")
    pend = export.info_from_run({"env.name": "pendulum", "network.activation": "relu"}, {}, "r")
    assert (pend.observation, pend.obs_dim, pend.n_actions) == ("pendulum", 3, 21)
    assert pend.action_values[0] == -2.0 and pend.action_values[-1] == 2.0
    assert export.metadata(pend)["action_values"] == list(pend.action_values)
    with pytest.raises(export.ControllerError, match="network.activation"):
        export.info_from_run({"env.name": "cartpole"}, {}, "r")


def test_selected_iteration_rule():
    assert export.selected_iteration({0: 1.0, 1: 3.0, 2: 3.0, 3: float("nan")}) == 1
    assert export.selected_iteration({2: 0.5, 0: 0.5}) == 0
    with pytest.raises(export.ControllerError):
        export.selected_iteration({0: float("nan")})


@pytest.mark.slow
def test_errors_write_nothing(store, tmp_path, capsys):
    export_cli = cli("export")
    out = tmp_path / "never.pt"
    uri = ["--tracking-uri", store["uri"]]
    cases = [
        (["0123456789abcdef", "--out", str(out), *uri], "no run '0123456789abcdef'"),
        ([store["run_id"], "--iteration", "7", "--out", str(out), *uri],
         "no checkpoint for iteration 7 (checkpoints/q_iter_007.pt); it has iterations 0..2"),
        ([store["run_id"], "--out", str(out), "--tracking-uri", f"sqlite:///{tmp_path}/absent.db"],
         "no database file"),
    ]  # fmt: skip
    for argv, message in cases:
        assert export_cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("export: error:") and message in err, err
        assert not out.exists()
    assert not (tmp_path / "absent.db").exists()
    with pytest.raises(SystemExit) as exc:
        export_cli.main([store["run_id"], "--iteration", "1", "--selected", "--out", str(out)])
    assert exc.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
