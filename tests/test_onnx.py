"""ONNX controllers (src/export.py --format onnx; the onnx extra): ONNX Runtime's greedy actions
equal the network's on 10,000 states and its Q-values agree within float32 rounding, for both
heads, normalisation and the distilled policy, and acrobot's observations; the exported file
runs in Gymnasium through examples/run_onnx_controller.py with neither torch nor qmax importable,
and a balancing controller balances there."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import onnxruntime
import pytest
import torch

from conftest import ROOT
from qmax import analysis
from qmax.interop import export
from qmax.method.networks import QNetwork
from small_runs import cli, small_run

EXAMPLE = ROOT / "examples" / "run_onnx_controller.py"
# the example in a fresh interpreter where importing torch or qmax fails
WITHOUT_TORCH = (
    "import runpy, sys; sys.modules['torch'] = None; sys.modules['qmax'] = None; "
    "sys.argv = sys.argv[1:]; runpy.run_path(sys.argv[0], run_name='__main__')"
)


def session(path) -> onnxruntime.InferenceSession:
    return onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def network_of(state, activation: str, state_dim: int, n_actions: int, head: str) -> QNetwork:
    net = QNetwork(
        (state["0.weight"].shape[0],), activation, torch.Generator(), state_dim=state_dim,
        n_actions=n_actions, head=head,
    )  # fmt: skip
    net.load_state_dict(state)
    return net


def cartpole_states(n: int) -> torch.Tensor:
    """``n`` seeded states over cart-pole's non-terminal box, as float32 values (n, 4) float64."""
    g = torch.Generator().manual_seed(0)
    box = torch.tensor([2.4, 2.0, 0.21, 2.0], dtype=torch.float64)
    return ((torch.rand(n, 4, generator=g, dtype=torch.float64) * 2 - 1) * box).float().double()


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides, head",
    [
        (("mode=max",), "action_input"),
        (("network.normalize=true", "network.activation=tanh"), "action_input"),
        (("network.head=per_action", "network.normalize=true", "targets.actions=all"), "per_action"),
        (("targets.actions=all", "policy.distill=true"), "action_input"),
    ],
    ids=["plain", "normalized-tanh", "per-action-normalized", "distilled"],
)  # fmt: skip
def test_onnx_runtime_acts_as_the_network_on_10000_states(tmp_path, overrides, head):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    run_id = small_run(uri, tmp_path, *overrides)
    out = tmp_path / "controller.onnx"
    assert cli("export").main(
        [run_id, "--iteration", "2", "--format", "onnx", "--out", str(out), "--tracking-uri", uri]
    ) == 0  # fmt: skip
    meta = export.onnx_metadata(out)
    assert meta["run_id"] == run_id and meta["iteration"] == 2 and meta["env"] == "cartpole"
    state = export.load_checkpoint(analysis.open_store(uri), run_id, 2)
    activation = "tanh" if "network.activation=tanh" in overrides else "relu"
    net = network_of(state, activation, 4, 2, head)
    s = cartpole_states(10_000)
    actions, q = session(out).run(None, {"observation": s.float().numpy()})
    assert actions.dtype == np.int64 and actions.shape == (10_000,)
    want = net.greedy(s).numpy()
    assert 0 < want.sum() < len(want)  # both actions occur: the test can tell them apart
    np.testing.assert_array_equal(actions, want)
    # float32 rounding: the sums over the hidden units in another order (ONNX Runtime's kernels)
    want_q = net.q_values(s).numpy()
    np.testing.assert_allclose(q, want_q, rtol=0, atol=1e-5 * max(1.0, np.abs(want_q).max()))


def acrobot_observations(n: int) -> np.ndarray:
    """Acrobot-v1 observations of ``n`` seeded states: (cos, sin) of both angles, velocities."""
    rng = np.random.default_rng(0)
    th = rng.uniform(-math.pi, math.pi, (n, 2))
    vel = rng.uniform(-4, 4, (n, 2))
    cols = [np.cos(th[:, 0]), np.sin(th[:, 0]), np.cos(th[:, 1]), np.sin(th[:, 1]), *vel.T]
    return np.stack(cols, axis=1).astype(np.float32)


def test_acrobot_observations_give_the_torchscript_controllers_actions(tmp_path):
    for head in ("action_input", "per_action"):
        net = QNetwork(
            (32,), "relu", torch.Generator().manual_seed(3), state_dim=4, n_actions=3, head=head
        )
        info = export.ControllerInfo(
            env="acrobot", observation="acrobot", state_dim=4, n_actions=3,
            action_names=("-1", "0", "+1"), activation="relu",
        )  # fmt: skip
        controller = export.Controller(net.state_dict(), info)
        path = export.save_onnx(controller, tmp_path / f"{head}.onnx", export.metadata(info))
        obs = acrobot_observations(10_000)
        actions, q = session(path).run(None, {"observation": obs})
        scripted = export.script(controller)
        want_q = scripted.q_values(scripted.states(torch.from_numpy(obs))).numpy()
        # the angles in float32 (ONNX Runtime has no float64 atan): the values within rounding
        np.testing.assert_allclose(q, want_q, rtol=0, atol=1e-5 * max(1.0, np.abs(want_q).max()))
        want = scripted(torch.from_numpy(obs)).numpy()
        gap = np.sort(want_q, axis=1)[:, -1] - np.sort(want_q, axis=1)[:, -2]
        clear = gap > 1e-4  # away from a tie that an ulp could flip
        assert clear.mean() > 0.99 and len(set(want.tolist())) == 3
        np.testing.assert_array_equal(actions[clear], want[clear])


# Cart-pole's balancing rule (qmax.data.behaviour.BALANCE_GAINS: push right where k . s > 0) as
# a per-action network: hidden units relu(k . s) and relu(-k . s), Q(s, right) the first and
# Q(s, left) the second, so the greedy action is the rule's.
GAINS = [0.07, 0.1, 1.0, 0.25]


def balancing_controller() -> export.Controller:
    net = QNetwork((2,), "relu", torch.Generator(), state_dim=4, n_actions=2, head="per_action")
    state = net.state_dict()
    k = torch.tensor(GAINS, dtype=state["0.weight"].dtype)
    state["0.weight"] = torch.stack([k, -k])
    state["0.bias"] = torch.zeros_like(state["0.bias"])
    state["2.weight"] = torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=state["2.weight"].dtype)
    state["2.bias"] = torch.zeros_like(state["2.bias"])
    info = export.ControllerInfo(
        env="cartpole", observation="identity", state_dim=4, n_actions=2,
        action_names=("left", "right"), activation="relu", run_id="balance",
    )  # fmt: skip
    return export.Controller(state, info)


def play(path, *args: str) -> str:
    proc = subprocess.run(
        [sys.executable, "-c", WITHOUT_TORCH, str(EXAMPLE), str(path), *args],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def play_both(onnx_path, pt_path, *args: str, line: str) -> str:
    """Both files through their examples (the ONNX one without torch or qmax) on the same
    episodes: the printed ``line`` (e.g. "episode lengths") is the same; the ONNX output."""
    onnx_out = play(onnx_path, *args)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "run_controller.py"), str(pt_path), *args],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    found = [x for x in onnx_out.splitlines() if x.startswith(line)]
    assert found and found[0] in proc.stdout  # the same episodes, step for step
    return onnx_out


@pytest.mark.slow
def test_an_onnx_controller_balances_in_gymnasium_without_torch_or_qmax(tmp_path):
    path = export.save_onnx(balancing_controller(), tmp_path / "balance.onnx", {"run_id": "b"})
    out = play(path, "--env", "CartPole-v1", "--episodes", "5", "--max-steps", "2000")
    assert "5/5 episodes reached the time limit of 2000 steps" in out
    assert "controller: b iteration ?" in out


@pytest.mark.slow
def test_an_exported_runs_onnx_controller_plays_as_its_torchscript_twin(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    run_id = small_run(uri, tmp_path, "mode=max")
    onnx_path, pt_path = tmp_path / "c.onnx", tmp_path / "c.pt"
    common = [run_id, "--tracking-uri", uri]
    assert cli("export").main([*common, "--format", "onnx", "--out", str(onnx_path)]) == 0
    assert cli("export").main([*common, "--out", str(pt_path)]) == 0
    args = ("--env", "CartPole-v1", "--episodes", "6", "--max-steps", "300", "--seed", "4")
    play_both(onnx_path, pt_path, *args, line="episode lengths")
    meta = json.loads(json.dumps(export.onnx_metadata(onnx_path)))
    assert meta["selection"].startswith("selected: highest policy_value")


def pendulum_controller() -> export.Controller:
    """A seeded per-action network on the pendulum's grid view (21 candidate torques: every one
    is some state's best), as a run exports it."""
    from qmax.envs import GRIDDED

    view = GRIDDED["pendulum"]
    net = QNetwork(
        (32,),
        "relu",
        torch.Generator().manual_seed(5),
        state_dim=2,
        n_actions=21,
        head="per_action",
    )
    info = export.ControllerInfo(
        env="pendulum", observation="pendulum", state_dim=2, n_actions=21,
        action_names=tuple(view.action_names), activation="relu", run_id="pend",
        action_values=tuple(view.action_values),
    )  # fmt: skip
    return export.Controller(net.state_dict(), info)


@pytest.mark.slow
def test_a_pendulum_controller_emits_box_torques_in_onnx_and_torchscript(tmp_path):
    """The continuous action's controller emits the candidate's torque, (B, 1) float32, in ONNX
    Runtime as in TorchScript, and both play Pendulum-v1 through the examples step for step."""
    controller = pendulum_controller()
    meta = export.metadata_of(controller)
    assert meta["action_values"][0] == -2.0 and meta["action_values"][-1] == 2.0
    onnx_path = export.save_onnx(controller, tmp_path / "pend.onnx", meta)
    scripted = export.script(controller)
    pt_path = export.save(scripted, tmp_path / "pend.pt", meta)
    rng = np.random.default_rng(1)
    th, thdot = rng.uniform(-math.pi, math.pi, 10_000), rng.uniform(-8, 8, 10_000)
    obs = np.stack([np.cos(th), np.sin(th), thdot], axis=1).astype(np.float32)
    actions, q = session(onnx_path).run(None, {"observation": obs})
    assert actions.dtype == np.float32 and actions.shape == (10_000, 1)
    want = scripted(torch.from_numpy(obs)).numpy()
    index = scripted.action_index(torch.from_numpy(obs)).numpy()
    assert want.dtype == np.float32 and want.shape == (10_000, 1)
    np.testing.assert_array_equal(want[:, 0], np.asarray(meta["action_values"], np.float32)[index])
    assert len(set(index.tolist())) > 3  # several torques occur: the test can tell them apart
    gap = np.sort(q, axis=1)[:, -1] - np.sort(q, axis=1)[:, -2]
    clear = gap > 1e-4  # away from a tie that float32 rounding could flip
    assert clear.mean() > 0.99
    np.testing.assert_array_equal(actions[clear], want[clear])
    args = ("--env", "Pendulum-v1", "--episodes", "3", "--max-steps", "200", "--seed", "2")
    onnx_out = play_both(onnx_path, pt_path, *args, line="mean return")  # the same torques
    assert "episode lengths: [200, 200, 200]" in onnx_out
