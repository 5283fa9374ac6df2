"""The continuous-action envs as the method runs them: their grid views (qmax.envs.grid) against
the box definitions and Gymnasium, the data they collect, the upright success, and real runs.

Gymnasium is the reference: a grid action ``i`` is sent to it as the float32 box action
``action_values[i]`` (``Env.gym_action``), from states written with ``env.set_state``.
"""

import json
import math

import gymnasium
import numpy as np
import pytest
import torch

from conftest import compose_config
from qmax import envs
from qmax.data import sources
from qmax.data.behaviour import BUILTIN
from qmax.envs import CONTINUOUS, GRIDDED, grid, pendulum
from qmax.method.evaluate import settled_episodes
from qmax.method.networks import QNetwork, action_gap
from qmax.models import EquationsModel
from small_runs import small_run

NAMES = sorted(GRIDDED)
N_STATES = 2_000
STATE_RANGES = {  # beyond the speed limits and the walls; the pendulum's angle in its chart
    "pendulum": ([-math.pi, -9.0], [math.pi, 9.0]),
    "mountaincar_continuous": ([-1.3, -0.09], [0.7, 0.09]),
}


def random_states(name: str, n: int, seed: int = 0) -> np.ndarray:
    low, high = STATE_RANGES[name]
    s = np.random.default_rng(seed).uniform(low, high, size=(n, 2))
    if name == "mountaincar_continuous":  # Gymnasium's state after a step is float32
        s = s.astype(np.float32).astype(np.float64)
    return s


def test_grid_values_and_nearest():
    u = grid.values((-2.0, 2.0))
    assert u.shape == (21,) and u[0] == -2.0 and u[-1] == 2.0 and u[10] == 0.0
    assert np.all(np.diff(u) > 0)
    np.testing.assert_array_equal(u, u.astype(np.float32).astype(np.float64))  # float32 values
    np.testing.assert_allclose(np.diff(u), 0.2, rtol=1e-6)
    i = grid.nearest(u, np.array([-5.0, -2.0, -1.9, -1.89, 0.05, 0.1, 3.0]))
    np.testing.assert_array_equal(i, [0, 0, 0, 1, 10, 10, 20])  # ties (-1.9, 0.1) to the lower
    with pytest.raises(ValueError, match="at least 2"):
        grid.values((0.0, 1.0), 1)
    with pytest.raises(ValueError, match="continuous env"):
        grid.view(envs.get("cartpole"), u, jit_step=None, jit_reward=None, jit_terminal=None)


@pytest.mark.parametrize("name", NAMES)
def test_view_is_the_box_env_at_the_grid_action(name):
    """Step and reward of action i are the continuous env's at ``action_values[i]`` (the
    pendulum's angle wrapped into [-pi, pi)), in torch and in the compiled twins."""
    view, box = GRIDDED[name], CONTINUOUS[name]
    s = torch.from_numpy(random_states(name, N_STATES))
    a = torch.randint(21, (N_STATES,), generator=torch.Generator().manual_seed(1))
    u = torch.tensor(view.action_values, dtype=torch.float64)[a]
    expected = box.step(s, u)
    if name == "pendulum":
        expected[:, 0] = pendulum.angle_normalize(expected[:, 0])
    s1 = view.step(s, a)
    torch.testing.assert_close(s1, expected, rtol=0, atol=0)
    torch.testing.assert_close(view.reward(s, a, s1), box.reward(s, u, s1), rtol=0, atol=0)
    for k in range(0, N_STATES, 97):
        x, i = s[k].tolist(), int(a[k])
        nxt = view.jit_step(*x, i)
        assert max(abs(p - q) for p, q in zip(nxt, s1[k].tolist(), strict=True)) <= 1e-12
        assert view.jit_reward(*x, i, *nxt) == pytest.approx(float(view.reward(
            s[k : k + 1], a[k : k + 1], torch.tensor([nxt], dtype=torch.float64)
        )[0]), abs=1e-12)  # fmt: skip
        assert view.jit_terminal(*nxt) == bool(view.terminal(torch.tensor([nxt]))[0])


@pytest.mark.parametrize("name", NAMES)
def test_view_agrees_with_gymnasium(name):
    """One step of Gymnasium from each state, sent ``gym_action(i)``: the same next state (the
    pendulum's read wrapped, so equal to rounding), reward (ours is the env's) and termination."""
    view = GRIDDED[name]
    genv = gymnasium.make(view.gym_id)
    genv.reset(seed=0)
    states = random_states(name, 300, seed=2)
    rng = np.random.default_rng(3)
    worst = 0.0
    for x in states:
        i = int(rng.integers(21))
        view.set_state(genv.unwrapped, x)
        _, r, terminated, _, _ = genv.step(view.gym_action(i))
        got = view.get_state(genv.unwrapped)
        s1 = view.step(torch.from_numpy(x[None]), torch.tensor([i]))[0].numpy()
        worst = max(worst, float(np.abs(got - s1).max()))
        assert bool(view.terminal(torch.from_numpy(s1[None]))[0]) == terminated
        ours = float(
            view.reward(torch.from_numpy(x[None]), torch.tensor([i]), torch.from_numpy(s1[None]))[0]
        )
        assert ours == pytest.approx(float(r), abs=1e-9)
    genv.close()
    assert worst <= (1e-12 if name == "pendulum" else 0.0)


def test_gym_action_is_the_float32_box_action():
    view = GRIDDED["pendulum"]
    a = view.gym_action(3)
    assert a.dtype == np.float32 and a.shape == (1,) and float(a[0]) == view.action_values[3]
    assert envs.get("cartpole").gym_action(np.int64(1)) == 1


@pytest.mark.parametrize("name", NAMES)
def test_random_and_expert_data(tmp_path, name):
    """The random regime's actions are uniform grid indices (every one present), the expert's the
    controller's nearest grid action; the states are the view's (the pendulum's wrapped), each
    logged transition is the view's own step and reward, and the same seed gives the same data."""
    data = {}
    for regime in ("random", "expert"):
        cfg = compose_config(
            f"env={name}", f"dataset={regime}", "dataset.size=600", f"dataset.cache_dir={tmp_path}"
        )
        prep = sources.prepare(sources.Request.of(cfg))
        assert prep.env is GRIDDED[name]
        d = data[regime] = prep.load()
        assert d.a_t.dtype == torch.int64 and int(d.a_t.min()) >= 0 and int(d.a_t.max()) < 21
        env = prep.env
        cont = ~d.terminal_t
        torch.testing.assert_close(d.s_tp1[cont], env.step(d.s_t, d.a_t)[cont], rtol=0, atol=1e-12)
        torch.testing.assert_close(d.r_t, env.reward(d.s_t, d.a_t, d.s_tp1), rtol=0, atol=0)
        if name == "pendulum":
            assert float(d.s_t[:, 0].abs().max()) <= math.pi
    assert set(data["random"].a_t.tolist()) == set(range(21))
    again = sources.prepare(sources.Request.of(compose_config(
        f"env={name}", "dataset=random", "dataset.size=600", f"dataset.cache_dir={tmp_path}/again"
    ))).load()  # fmt: skip
    torch.testing.assert_close(again.s_t, data["random"].s_t, rtol=0, atol=0)
    # the expert's actions are mostly the controller's (5 % random): the extremes and the LQR's
    assert data["expert"].a_t.unique().numel() > 2


@pytest.mark.parametrize("name", NAMES)
def test_grid_controller_succeeds_in_gymnasium(name):
    """The built-in controller rounded to the grid, run in Gymnasium itself (reset seeds 0-49):
    the pendulum upright and still over its last 50 of 200 steps, the car at the goal."""
    view = GRIDDED[name]
    ctl = next(iter(BUILTIN[name].values()))
    box = {"pendulum": pendulum, "mountaincar_continuous": envs.mountaincar_continuous}[name]
    wins = 0
    for seed in range(50):
        genv = gymnasium.make(view.gym_id)
        obs, _ = genv.reset(seed=seed)
        traj = []
        for _ in range(200 if name == "pendulum" else 999):
            i = int(ctl(np.asarray(obs, dtype=np.float32)[None])[0])
            obs, _, terminated, truncated, _ = genv.step(view.gym_action(i))
            traj.append(box.ENV.get_state(genv.unwrapped))
            if terminated or truncated:
                break
        t = np.array(traj)
        wins += bool(box.success(t[:, 0], t[:, 1]))
        genv.close()
    assert wins >= (48 if name == "pendulum" else 50)


def test_settled_episodes_counts_the_last_states():
    """Success ``upright``: the last 50 states settled. Held at the top from the top it succeeds;
    hanging with no torque it never does; a policy that lets go in the last steps fails."""
    env = GRIDDED["pendulum"]
    model = EquationsModel(env).mean
    top = torch.zeros(4, 2, dtype=torch.float64)
    hold = BUILTIN["pendulum"]["swing_up"]

    def lqr(s):
        obs = torch.stack((s[:, 0].cos(), s[:, 0].sin(), s[:, 1]), 1).numpy().astype(np.float32)
        return torch.from_numpy(hold(obs))

    assert settled_episodes(lqr, model, top, 200, env.settled, 50).success_rate == 1.0
    bottom = torch.tensor([[math.pi - 1e-9, 0.0]] * 4, dtype=torch.float64)
    no_torque = lambda s: torch.full((s.shape[0],), 10)  # noqa: E731 (the grid's 0 torque)
    assert settled_episodes(no_torque, model, bottom, 200, env.settled, 50).success_rate == 0.0
    # settled from the top for 170 steps, then pushed over by full torque: not settled at the end
    steps = iter(range(10**6))
    late = lambda s: torch.full((s.shape[0],), 20 if next(steps) >= 170 else 10)  # noqa: E731
    assert settled_episodes(late, model, top[:1], 200, env.settled, 50).success_rate == 0.0
    with pytest.raises(ValueError, match="at least 50"):
        settled_episodes(lqr, model, top, 20, env.settled, 50)
    starts = env.reset_states(500, torch.Generator().manual_seed(0))
    assert settled_episodes(lqr, model, starts, 200, env.settled, 50).success_rate >= 0.99


@pytest.mark.parametrize("name", NAMES)
def test_a_real_run(tmp_path, name):
    """One small run of the method on each grid view (max mode, every action's target, the
    distilled policy): it fits, rolls out over the 21 actions, evaluates by the env's success
    and logs; the exported controller emits the candidates' box actions."""
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    run_id = small_run(
        uri, tmp_path, f"env={name}", "mode=max", "dataset.size=400", "rollout.horizon=20",
        "eval.steps=60" if name == "pendulum" else "eval.steps=40", "eval.episodes=20",
    )  # fmt: skip
    run = MlflowClient(uri).get_run(run_id)
    assert run.info.status == "FINISHED"
    assert 0.0 <= run.data.metrics["success_rate"] <= 1.0
    assert run.data.params["env.name"] == name
    # its controller, exported, plays Gymnasium itself: on Gymnasium's observations it picks the
    # network's greedy candidate on the internal (for the pendulum, wrapped) state and emits that
    # candidate's box action, which Gymnasium's step takes as it is
    from qmax import analysis
    from qmax.interop import export

    client = analysis.open_store(uri)
    ctrl = export.from_run(client, run_id, 1)
    meta = json.loads(ctrl.qmax_json)
    module = export.script(ctrl)
    view = GRIDDED[name]
    assert meta["action_values"] == list(view.action_values) and module.n_actions == 21
    state = export.load_checkpoint(client, run_id, 1)
    net = QNetwork((state["0.weight"].shape[0],), "relu", torch.Generator(), state_dim=2,
                   n_actions=21)  # fmt: skip
    net.load_state_dict(state)
    genv = gymnasium.make(view.gym_id)
    obs, _ = genv.reset(seed=0)
    sent = set()
    for _ in range(100):
        o = torch.from_numpy(np.asarray(obs, dtype=np.float32)[None])
        a, box = module.action_index(o), module(o)
        assert box.dtype == torch.float32 and box.shape == (1, 1)
        assert float(box[0, 0]) == view.action_values[int(a[0])] == view.gym_action(int(a[0]))[0]
        s = torch.from_numpy(view.get_state(genv.unwrapped)[None])
        assert torch.equal(a, net.greedy(s)) or _near_tie(net, s)
        sent.add(float(box[0, 0]))
        obs, _, terminated, truncated, _ = genv.step(box[0].numpy())
        if terminated or truncated:
            break
    genv.close()
    assert sent <= set(view.action_values)


def _near_tie(net: QNetwork, s: torch.Tensor) -> bool:
    """Whether the best two candidates' Q-values are within float32 rounding of the state (the
    exported controller sees the angle through float32 cos and sin)."""
    q = net.q_values(s)
    return float(action_gap(q)[0]) <= 1e-4 * max(1.0, float(q.amax().abs()))
