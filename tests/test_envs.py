"""qmax.envs against Gymnasium: dynamics, termination, reward, reset, batching, numba twins, probe.

Parametrized over every environment in ``qmax.envs.ENVS`` (cart-pole has more tests of its own in
test_cartpole.py). Gymnasium is the reference: each environment is stepped by ``gymnasium.make``
from states written with ``env.set_state``.
"""

import math

import gymnasium
import numpy as np
import pytest
import torch

from qmax.envs import ENVS, acrobot, mountaincar
from qmax.method.backends import evaluate as evaluate_greedy
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel

NAMES = sorted(ENVS)
SUCCESS_OF = {"cartpole": "survive", "acrobot": "goal", "mountaincar": "goal"}
TOL = 1e-12  # max |ours - Gymnasium| after one step; the torch functions differ by ulps
REPLAY_TOL = 1e-9  # ... after a whole episode run free (acrobot amplifies ulps along it)

# Random-state ranges that cover and exceed the termination/goal regions and the velocity bounds.
STATE_RANGES = {
    "cartpole": ([-3.0, -3.0, -0.3, -3.0], [3.0, 3.0, 0.3, 3.0]),  # |x| > 2.4, |theta| > 0.2094
    # angles beyond [-pi, pi] (wrapped after the step), velocities beyond 4 pi and 9 pi
    "acrobot": (
        [-1.5 * math.pi, -1.5 * math.pi, -5 * math.pi, -10 * math.pi],
        [1.5 * math.pi, 1.5 * math.pi, 5 * math.pi, 10 * math.pi],
    ),
    # beyond both walls, the goal (x >= 0.5, v >= 0) and the speed limit 0.07
    "mountaincar": ([-1.3, -0.09], [0.7, 0.09]),
}
N_STATES = 10_000
F32_TENTH = float(np.float32(0.1))  # 0.10000000149...: acrobot's reset bound after float32 rounding
# Reset distributions: (low, high) per state variable, both inclusive.
RESET_BOUNDS = {
    "cartpole": ([-0.05] * 4, [0.05] * 4),
    "acrobot": ([-F32_TENTH] * 4, [F32_TENTH] * 4),
    "mountaincar": ([-0.6, 0.0], [-0.4, 0.0]),
}


def random_states(name: str, n: int, seed: int = 0) -> np.ndarray:
    low, high = STATE_RANGES[name]
    return np.random.default_rng(seed).uniform(low, high, size=(n, len(low)))


def jit_step_all(env, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``env.jit_step`` row by row: (N, d) float64."""
    out = np.empty_like(states)
    for i in range(len(states)):
        out[i] = env.jit_step(*states[i], int(actions[i]))
    return out


def gym_one_step(env, states: np.ndarray, action: int):
    """Gymnasium's step from each state: (next states, rewards, terminated)."""
    genv = gymnasium.make(env.gym_id)
    genv.reset(seed=0)
    s_next = np.empty_like(states)
    rewards = np.empty(len(states))
    terminated = np.empty(len(states), dtype=bool)
    for i, s in enumerate(states):
        env.set_state(genv.unwrapped, s)
        _, rewards[i], terminated[i], _, _ = genv.step(action)
        s_next[i] = env.get_state(genv.unwrapped)
    genv.close()
    return s_next, rewards, terminated


# -- (a) one step from 10,000 random states, every action ---------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_one_step_matches_gymnasium_on_random_states(name):
    env = ENVS[name]
    states = random_states(name, N_STATES)
    s_t = torch.from_numpy(states)
    for action in range(env.n_actions):
        gym_next, gym_reward, gym_term = gym_one_step(env, states, action)
        a_t = torch.full((len(states),), action)
        ours = env.step(s_t, a_t)
        jit = jit_step_all(env, states, np.full(len(states), action))
        d_torch = float(np.abs(ours.numpy() - gym_next).max())
        d_jit = float(np.abs(jit - gym_next).max())
        n_torch = int((ours.numpy() != gym_next).any(axis=1).sum())
        n_jit = int((jit != gym_next).any(axis=1).sum())
        print(
            f"{name} action {action} ({env.action_names[action]}): max |torch - gym| = "
            f"{d_torch:.3e} ({n_torch} of {len(states)} states not bit-equal), "
            f"max |numba - gym| = {d_jit:.3e} ({n_jit} not bit-equal)"
        )
        assert d_torch <= TOL
        assert d_jit <= TOL
        np.testing.assert_array_equal(env.terminal(ours).numpy(), gym_term)
        np.testing.assert_array_equal([env.jit_terminal(*s) for s in jit], gym_term)
        # the sample is informative: both outcomes occur, and the bounds act
        assert 0.02 < gym_term.mean() < 0.98
        if name == "acrobot":
            assert (np.abs(gym_next[:, 2]) == acrobot.MAX_VEL_1).any()
            assert (np.abs(gym_next[:, 3]) == acrobot.MAX_VEL_2).any()
        if name == "mountaincar":
            assert (np.abs(gym_next[:, 1]) == mountaincar.MAX_SPEED).any()
            assert ((gym_next[:, 0] == mountaincar.MIN_POSITION) & (gym_next[:, 1] == 0)).any()
            assert (gym_next[:, 0] == mountaincar.MAX_POSITION).any()
        if name == "cartpole":  # our reward is the paper's; Gymnasium pays 1 on every first step
            assert (gym_reward == 1.0).all()
        else:  # acrobot and mountain car use Gymnasium's own reward
            np.testing.assert_array_equal(env.reward(s_t, a_t, ours).numpy(), gym_reward)


# -- (b) whole episodes of random actions from Gymnasium's resets ---------------------------------
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_model_replays_gymnasium_episodes(name, seed):
    """Random-action episodes (to termination or Gymnasium's time limit) from Gymnasium's resets.

    Three replays: torch and numba each running free from the start state (an ulp of difference
    grows along an episode, about tenfold per 100 acrobot steps, hence REPLAY_TOL), and torch
    stepped from Gymnasium's state every step (one step's difference, TOL).
    """
    env = ENVS[name]
    n_envs = 4
    genvs = [gymnasium.make(env.gym_id) for _ in range(n_envs)]
    for k, genv in enumerate(genvs):
        genv.reset(seed=100 * seed + k)
    gym_s = np.stack([env.get_state(genv.unwrapped) for genv in genvs])
    low, high = RESET_BOUNDS[name]
    assert ((gym_s >= low) & (gym_s <= high)).all()
    s = torch.from_numpy(gym_s)
    s_jit = gym_s.copy()
    model = EquationsModel(env)
    alive = np.ones(n_envs, dtype=bool)
    rng = np.random.default_rng(seed)
    steps = 0
    diff = {"torch": 0.0, "numba": 0.0, "torch one-step": 0.0}
    while alive.any():
        actions = rng.integers(0, env.n_actions, size=n_envs)
        a_t = torch.from_numpy(actions)
        tr = model(s, a_t)
        forced = model(torch.from_numpy(gym_s), a_t)
        s_jit_t, s_jit = s_jit, jit_step_all(env, s_jit, actions)
        gym_s = gym_s.copy()
        for k in np.flatnonzero(alive):
            _, reward, terminated, truncated, _ = genvs[k].step(int(actions[k]))
            gym_s[k] = env.get_state(genvs[k].unwrapped)
            for key, ours in (
                ("torch", tr.s_tp1[k].numpy()),
                ("numba", s_jit[k]),
                ("torch one-step", forced.s_tp1[k].numpy()),
            ):
                diff[key] = max(diff[key], float(np.abs(ours - gym_s[k]).max()))
            assert bool(tr.terminal_t[k]) == terminated
            assert bool(forced.terminal_t[k]) == terminated
            assert env.jit_terminal(*s_jit[k]) == terminated
            if name != "cartpole":
                assert float(tr.r_t[k]) == reward
                assert env.jit_reward(*s_jit_t[k], int(actions[k]), *s_jit[k]) == reward
            alive[k] = not (terminated or truncated)
        s = tr.s_tp1
        steps += 1
    print(
        f"{name} seed {seed}: {steps} steps, max |ours - gym|: "
        + ", ".join(f"{key} {value:.3e}" for key, value in diff.items())
    )
    assert diff["torch"] <= REPLAY_TOL and diff["numba"] <= REPLAY_TOL
    assert diff["torch one-step"] <= TOL
    assert steps > 5
    for genv in genvs:
        genv.close()


# -- (c) the reset distribution --------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_reset_states_in_bounds_seeded_reproducible(name):
    env = ENVS[name]
    s = env.reset_states(5000, torch.Generator().manual_seed(3))
    assert s.shape == (5000, env.state_dim) and s.dtype == torch.float64
    low = torch.tensor(RESET_BOUNDS[name][0], dtype=torch.float64)
    high = torch.tensor(RESET_BOUNDS[name][1], dtype=torch.float64)
    assert bool(((s >= low) & (s <= high)).all())
    spread = high - low
    varies = spread > 0
    # the whole interval is used, and uniformly (mean in the middle)
    assert bool((s.amin(0)[varies] < low[varies] + 0.01 * spread[varies]).all())
    assert bool((s.amax(0)[varies] > high[varies] - 0.01 * spread[varies]).all())
    mid = (low + high) / 2
    assert bool(((s.mean(0) - mid).abs() <= 0.02 * spread + 1e-15).all())
    assert torch.equal(s, env.reset_states(5000, torch.Generator().manual_seed(3)))
    assert not torch.equal(s, env.reset_states(5000, torch.Generator().manual_seed(4)))
    # Gymnasium's own resets lie in the same bounds
    genv = gymnasium.make(env.gym_id)
    for seed in range(20):
        genv.reset(seed=seed)
        g = env.get_state(genv.unwrapped)
        assert g.shape == (env.state_dim,)
        assert ((g >= low.numpy()) & (g <= high.numpy())).all()
    genv.close()


def test_acrobot_reset_states_are_float32_values_like_gymnasium():
    s = acrobot.ENV.reset_states(1000, torch.Generator().manual_seed(0))
    assert torch.equal(s.to(torch.float32).to(torch.float64), s)
    genv = gymnasium.make("Acrobot-v1")
    genv.reset(seed=0)
    assert genv.unwrapped.state.dtype == np.float32  # Gymnasium's reset state; steps are float64
    genv.step(1)
    assert genv.unwrapped.state.dtype == np.float64
    genv.close()


def test_mountaincar_gymnasium_state_is_float64():
    """Gymnasium's MountainCar keeps float64 (only its observation is float32)."""
    genv = gymnasium.make("MountainCar-v0")
    obs, _ = genv.reset(seed=0)
    assert obs.dtype == np.float32
    assert genv.unwrapped.state.dtype == np.float64
    obs, *_ = genv.step(2)
    assert obs.dtype == np.float32
    assert all(isinstance(v, np.float64) for v in genv.unwrapped.state)
    genv.close()


# -- (d) batching ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_torch_functions_are_batched_over_leading_dimensions(name):
    env = ENVS[name]
    d = env.state_dim
    s = torch.from_numpy(random_states(name, 15, seed=1)).reshape(3, 5, d)
    a = torch.randint(0, env.n_actions, (3, 5), generator=torch.Generator().manual_seed(0))
    s_next = env.step(s, a)
    assert s_next.shape == (3, 5, d) and s_next.dtype == torch.float64
    flat_next = env.step(s.reshape(-1, d), a.reshape(-1))
    assert torch.equal(s_next.reshape(-1, d), flat_next)
    r = env.reward(s, a, s_next)
    assert r.shape == (3, 5) and r.dtype == torch.float64
    assert torch.equal(r.reshape(-1), env.reward(s.reshape(-1, d), a.reshape(-1), flat_next))
    term = env.terminal(s_next)
    assert term.shape == (3, 5) and term.dtype == torch.bool
    assert torch.equal(term.reshape(-1), env.terminal(flat_next))
    # a single state with a 0-d action
    one = env.step(s[1, 2], a[1, 2])
    assert one.shape == (d,)
    torch.testing.assert_close(one, s_next[1, 2], rtol=0, atol=TOL)
    assert env.terminal(one).shape == ()
    assert env.reward(s[1, 2], a[1, 2], one).shape == ()


@pytest.mark.parametrize("name", NAMES)
def test_equations_model_transition(name):
    env = ENVS[name]
    s = torch.from_numpy(random_states(name, 7, seed=2))
    a = torch.arange(7) % env.n_actions
    tr = EquationsModel(env)(s, a)
    assert tr.s_tp1.shape == (7, env.state_dim) and tr.s_tp1.dtype == torch.float64
    assert tr.r_t.shape == (7,) and tr.r_t.dtype == torch.float64
    assert tr.terminal_t.shape == (7,) and tr.terminal_t.dtype == torch.bool
    assert torch.equal(tr.s_tp1, env.step(s, a))
    assert torch.equal(tr.r_t, env.reward(s, a, tr.s_tp1))
    assert torch.equal(tr.terminal_t, env.terminal(tr.s_tp1))


# -- (e) numba twins against the torch functions ---------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_numba_twins_agree_with_torch(name):
    env = ENVS[name]
    states = random_states(name, 3000, seed=5)
    actions = np.random.default_rng(6).integers(0, env.n_actions, size=len(states))
    s_t, a_t = torch.from_numpy(states), torch.from_numpy(actions)
    ours = env.step(s_t, a_t).numpy()
    jit = jit_step_all(env, states, actions)
    unequal = int((ours != jit).any(axis=1).sum())
    print(
        f"{name}: max |torch - numba| = {np.abs(ours - jit).max():.3e}, "
        f"{unequal} of {len(states)} states not bit-equal"
    )
    # Same expressions in the same order; only torch's vectorised cos/sin (and acrobot's squares,
    # see acrobot._pow) round differently from the C library's, now and then in the last bit.
    np.testing.assert_allclose(ours, jit, rtol=0, atol=TOL)
    assert unequal <= 0.05 * len(states)
    # reward and terminal on the same transitions
    s_next = torch.from_numpy(jit)
    jit_r = np.array(
        [env.jit_reward(*states[i], int(actions[i]), *jit[i]) for i in range(len(jit))]
    )
    np.testing.assert_array_equal(jit_r, env.reward(s_t, a_t, s_next).numpy())
    jit_term = np.array([env.jit_terminal(*s) for s in states])
    np.testing.assert_array_equal(jit_term, env.terminal(s_t).numpy())
    assert 0 < jit_term.sum() < len(states)
    assert isinstance(env.jit_terminal(*states[0]), bool)
    assert isinstance(env.jit_reward(*states[0], 0, *jit[0]), float)
    # the kernels' split step (prepare before the greedy pass), where the env has one: bit-equal
    assert (env.jit_prepare is None) == (env.jit_step_prepared is None)
    if env.jit_prepare is not None:
        split = np.array(
            [
                env.jit_step_prepared(*s, int(a), env.jit_prepare(*s))
                for s, a in zip(states, actions, strict=True)
            ]
        )
        np.testing.assert_array_equal(split, jit)


# -- (f) the probe and the interface ---------------------------------------------------------------
PROBE_RANGES = {
    "cartpole": (2, -0.2095, 0.2095),
    "acrobot": (0, -math.pi, math.pi),
    "mountaincar": (0, -1.2, 0.6),
}


@pytest.mark.parametrize("name", NAMES)
def test_probe_states_shape_and_range(name):
    env = ENVS[name]
    probe = env.probe
    assert (probe.variable, probe.low, probe.high) == PROBE_RANGES[name]
    assert len(probe.fixed) == env.state_dim and probe.label
    s = probe.states(101)
    assert s.shape == (101, env.state_dim) and s.dtype == torch.float64
    swept = s[:, probe.variable]
    assert float(swept[0]) == probe.low and float(swept[-1]) == probe.high
    assert bool((swept.diff() > 0).all())
    others = [k for k in range(env.state_dim) if k != probe.variable]
    fixed = torch.tensor(probe.fixed, dtype=torch.float64)[others]
    assert torch.equal(s[:, others], fixed.expand(101, -1))
    assert bool(torch.isfinite(env.step(s, torch.zeros(101, dtype=torch.long))).all())


@pytest.mark.parametrize("name", NAMES)
def test_interface_matches_gymnasium(name):
    env = ENVS[name]
    assert env.name == name
    assert env.success == SUCCESS_OF[name]
    assert len(env.state_names) == env.state_dim
    genv = gymnasium.make(env.gym_id)
    genv.reset(seed=0)
    assert genv.action_space.n == env.n_actions == len(env.action_names)
    s = env.get_state(genv.unwrapped)
    assert s.shape == (env.state_dim,) and s.dtype == np.float64
    # set_state then get_state is the identity, and Gymnasium steps from the state written
    x = random_states(name, 1, seed=9)[0]
    env.set_state(genv.unwrapped, x)
    np.testing.assert_array_equal(env.get_state(genv.unwrapped), x)
    genv.step(0)
    ours = env.step(torch.from_numpy(x), torch.tensor(0)).numpy()
    np.testing.assert_allclose(env.get_state(genv.unwrapped), ours, rtol=0, atol=TOL)
    genv.close()


# -- hand values of the new environments -----------------------------------------------------------
def test_acrobot_terminal_and_reward_hand_values():
    pi = math.pi
    cases = {
        (0.0, 0.0, 0.0, 0.0): False,  # hanging down: -cos 0 - cos 0 = -2
        (pi, 0.0, 0.0, 0.0): True,  # straight up: 2
        (pi / 2, 0.0, 0.0, 0.0): False,  # link 1 horizontal, link 2 in line: 0
        (pi / 2, pi / 2, 0.0, 0.0): False,  # link 2 straight up: 1, not > 1
        (pi / 2, pi / 2 - 0.01, 0.0, 0.0): False,
        (pi / 2 + 0.01, pi / 2, 0.0, 0.0): True,
        (0.0, pi, 10.0, -20.0): False,  # velocities never terminate
    }
    s = torch.tensor(list(cases), dtype=torch.float64)
    assert acrobot.terminal(s).tolist() == list(cases.values())
    assert [acrobot.terminal_nb(*row) for row in s.numpy()] == list(cases.values())
    r = acrobot.reward(s, torch.zeros(len(s), dtype=torch.long), s)
    assert r.tolist() == [0.0 if t else -1.0 for t in cases.values()]


def test_acrobot_wraps_and_bounds():
    # a fast spin: the angles leave [-pi, pi] and are wrapped, the velocities are clipped
    s = torch.tensor([[3.0, -3.0, 12.5, -28.0], [0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    s_next = acrobot.step(s, torch.tensor([2, 1]))
    assert bool((s_next[:, :2].abs() <= math.pi).all())
    assert bool((s_next[:, 2].abs() <= 4 * math.pi).all())
    assert bool((s_next[:, 3].abs() <= 9 * math.pi).all())
    # at rest it stays put (cos(-pi/2) = 6e-17, not 0, in the gravity terms, as in Gymnasium)
    assert float(s_next[1].abs().max()) < 1e-15
    # both angles wrapped around: they jumped by more than pi
    assert bool(((s_next[0, :2] - s[0, :2]).abs() > math.pi).all())


def test_mountaincar_hand_values():
    cases = {
        (0.5, 0.0): True,  # the goal: x >= 0.5 and v >= 0
        (0.6, 0.07): True,
        (0.5, -1e-9): False,
        (0.4999, 0.01): False,
        (-1.2, 0.0): False,
    }
    s = torch.tensor(list(cases), dtype=torch.float64)
    assert mountaincar.terminal(s).tolist() == list(cases.values())
    assert [mountaincar.terminal_nb(*row) for row in s.numpy()] == list(cases.values())
    assert mountaincar.reward(s, torch.zeros(len(s)), s).tolist() == [-1.0] * len(cases)
    # the left wall stops the car; the speed limit holds
    x = -math.pi / 6  # cos(3 x) = 0: no gravity, the push alone would take v to 0.071
    s = torch.tensor([[-1.19, -0.05], [x, 0.07]], dtype=torch.float64)
    s_next = mountaincar.step(s, torch.tensor([0, 2]))
    assert s_next[0].tolist() == [-1.2, 0.0]
    assert s_next[1].tolist() == [x + 0.07, 0.07]


def energy_pumping_net(env, variable: int, gain: float = 100.0) -> QNetwork:
    """A one-hidden-layer Q-network whose greedy policy pushes with the velocity ``s[variable]``
    (acrobot: the torque follows dtheta2):
    ``Q(s, a) = |x + a - 1|``, ``x = gain s[variable]`` (two ReLU units), so the last action wins
    for ``x > 0`` and the first for ``x < 0``. It reaches the goal of both goal tasks."""
    net = QNetwork(
        (2,), "relu", torch.Generator().manual_seed(0), state_dim=env.state_dim, n_actions=3
    )
    net.flat.zero_()
    w1, w2 = net.weights
    b1, _ = net.biases
    w1[variable] = torch.tensor([gain, -gain])
    w1[env.state_dim] = torch.tensor([1.0, -1.0])  # the action input
    b1.copy_(torch.tensor([-1.0, 1.0]))
    w2.fill_(1.0)
    return net


def gymnasium_episode_length(env, start: np.ndarray, policy, max_steps: int) -> tuple[int, bool]:
    """Episode length and whether it terminated, stepping ``gymnasium.make`` with ``policy``."""
    gym_env = gymnasium.make(env.gym_id, max_episode_steps=max_steps)
    gym_env.reset(seed=0)
    env.set_state(gym_env.unwrapped, start)
    for t in range(1, max_steps + 1):
        state = torch.from_numpy(env.get_state(gym_env.unwrapped))
        _, _, terminated, truncated, _ = gym_env.step(int(policy(state[None])[0]))
        if terminated or truncated:
            gym_env.close()
            return t, terminated
    raise AssertionError("Gymnasium's time limit did not end the episode")


@pytest.mark.parametrize(("name", "variable"), [("acrobot", 3), ("mountaincar", 1)])
def test_evaluator_episode_lengths_equal_gymnasium(name, variable):
    env = ENVS[name]
    net = energy_pumping_net(env, variable)
    steps = 500 if name == "acrobot" else 200
    start = env.reset_states(40, torch.Generator().manual_seed(7))
    fast = evaluate_greedy(env, net, start, steps, "numba")
    plain = evaluate_greedy(env, net, start, steps, "torch")
    gym = [gymnasium_episode_length(env, s.numpy(), net.greedy, steps) for s in start]
    assert fast.lengths.tolist() == [t for t, _ in gym] == plain.lengths.tolist()
    assert fast.success_rate == plain.success_rate == np.mean([done for _, done in gym])
    assert fast.success_rate > 0.5  # informative: most episodes reach the goal, at varied steps
    assert len(set(fast.lengths.tolist())) > 5
