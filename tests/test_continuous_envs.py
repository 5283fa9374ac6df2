"""qmax.envs.CONTINUOUS against Gymnasium: dynamics, reward, termination, reset, batching, numba
twins, the float32 facts, success and the built-in controllers.

Parametrized over ``Pendulum-v1`` and ``MountainCarContinuous-v0`` (the box-action environments,
kept apart from ``qmax.envs.ENVS``). Gymnasium is the reference: each is stepped by
``gymnasium.make`` from states written with ``env.set_state``, with float32 actions (the action
space's dtype). What is exact and what is not (the module docstrings say why):

* the next state: bit for bit, numba and torch, for both (torch's vectorised sine and cosine can
  differ from the C library's by an ulp: the pendulum's torch step is held to TOL, the car's
  float32 rounding absorbs it);
* the car's reward and termination: bit for bit;
* the pendulum's reward: Gymnasium squares through libm ``pow``/``powf``, which glibc does not
  round correctly in ~0.1 % of cases; ours multiplies: within REWARD_TOL.
"""

import math

import gymnasium
import numpy as np
import pytest
import torch

from conftest import ROOT
from qmax import envs
from qmax.envs import CONTINUOUS, mountaincar_continuous, pendulum
from qmax.envs.base import Env

NAMES = sorted(CONTINUOUS)
TOL = 1e-12  # max |torch - Gymnasium| after one step where torch's sine differs by an ulp
REPLAY_TOL = 1e-9  # ... after a whole episode run free
# the pendulum's reward: 2 float32 ulps of 0.001 u^2 <= 0.004 (2 * 2^-31 = 9.3e-10), plus float64
# ulps of the other squares
REWARD_TOL = 1e-9
N_STATES = 10_000
# Random states beyond Gymnasium's limits: pendulum angles beyond +-pi (never wrapped) and speeds
# beyond 8; the car beyond both walls, the goal (x >= 0.45, v >= 0) and the speed limit 0.07.
STATE_RANGES = {
    "pendulum": ([-3 * math.pi, -10.0], [3 * math.pi, 10.0]),
    "mountaincar_continuous": ([-1.3, -0.09], [0.7, 0.09]),
}
RESET_BOUNDS = {
    "pendulum": ([-math.pi, -1.0], [math.pi, 1.0]),
    "mountaincar_continuous": ([-0.6, 0.0], [-0.4, 0.0]),
}
ACTION_SPREAD = 1.5  # random actions uniform in 1.5 x the bounds: a third of them clipped


def random_states(name: str, n: int, seed: int = 0) -> np.ndarray:
    """(n, 2) float64 states; for the car, every other one rounded to float32 (Gymnasium's state
    after a step: the float32 path), the others float64 (its reset state's path)."""
    low, high = STATE_RANGES[name]
    s = np.random.default_rng(seed).uniform(low, high, size=(n, len(low)))
    if name == "mountaincar_continuous":
        s[::2] = s[::2].astype(np.float32)
    return s


def random_actions(env: Env, n: int, seed: int = 1) -> np.ndarray:
    """(n,) float32 actions uniform in ACTION_SPREAD x the bounds (outside them too)."""
    low, high = env.action_bounds
    mid, half = (low + high) / 2, ACTION_SPREAD * (high - low) / 2
    return np.random.default_rng(seed).uniform(mid - half, mid + half, size=n).astype(np.float32)


def jit_step_all(env, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``env.jit_step`` row by row: (N, d) float64."""
    out = np.empty_like(states)
    for i in range(len(states)):
        out[i] = env.jit_step(*states[i], float(actions[i]))
    return out


def gym_one_step(env, states: np.ndarray, actions: np.ndarray):
    """Gymnasium's step from each state with each float32 action: (next states, rewards,
    terminated)."""
    genv = gymnasium.make(env.gym_id)
    genv.reset(seed=0)
    s_next = np.empty_like(states)
    rewards = np.empty(len(states))
    terminated = np.empty(len(states), dtype=bool)
    for i, s in enumerate(states):
        env.set_state(genv.unwrapped, s)
        _, rewards[i], terminated[i], _, _ = genv.step(actions[i : i + 1])
        s_next[i] = env.get_state(genv.unwrapped)
    genv.close()
    return s_next, rewards, terminated


def not_equal(x: np.ndarray, y: np.ndarray) -> int:
    return int((x != y).reshape(len(x), -1).any(axis=1).sum())


# -- (a) one step from 10,000 random states and actions ------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_one_step_matches_gymnasium_on_random_states(name):
    env = CONTINUOUS[name]
    states, actions = random_states(name, N_STATES), random_actions(env, N_STATES)
    gym_next, gym_reward, gym_term = gym_one_step(env, states, actions)
    s_t, a_t = torch.from_numpy(states), torch.from_numpy(actions)
    ours = env.step(s_t, a_t).numpy()
    jit = jit_step_all(env, states, actions)
    r = env.reward(s_t, a_t, torch.from_numpy(ours)).numpy()
    r_jit = np.array(
        [env.jit_reward(*states[i], float(actions[i]), *jit[i]) for i in range(len(jit))]
    )
    d_r = float(np.abs(r - gym_reward).max())
    print(
        f"{name}: max |torch - gym| = {np.abs(ours - gym_next).max():.3e} "
        f"({not_equal(ours, gym_next)} of {N_STATES} states not bit-equal), max |numba - gym| = "
        f"{np.abs(jit - gym_next).max():.3e} ({not_equal(jit, gym_next)}); reward: max |torch - "
        f"gym| = {d_r:.3e} ({not_equal(r, gym_reward)} not bit-equal), numba "
        f"{np.abs(r_jit - gym_reward).max():.3e} ({not_equal(r_jit, gym_reward)})"
    )
    np.testing.assert_array_equal(jit, gym_next)
    np.testing.assert_allclose(ours, gym_next, rtol=0, atol=TOL)
    np.testing.assert_array_equal(env.terminal(torch.from_numpy(ours)).numpy(), gym_term)
    np.testing.assert_array_equal([env.jit_terminal(*s) for s in jit], gym_term)
    # the sample is informative: clipped actions, and the bounds act
    low, high = env.action_bounds
    assert 0.2 < ((actions < low) | (actions > high)).mean() < 0.5
    if name == "mountaincar_continuous":
        np.testing.assert_array_equal(ours, gym_next)  # the float32 rounding absorbs the cosine
        np.testing.assert_array_equal(r, gym_reward)
        np.testing.assert_array_equal(r_jit, gym_reward)
        assert 0.02 < gym_term.mean() < 0.98
        assert (np.abs(gym_next[:, 1]) == mountaincar_continuous.MAX_SPEED_F32).any()
        at_wall = gym_next[:, 0] == mountaincar_continuous.MIN_POSITION_F32
        assert (at_wall & (gym_next[:, 1] == 0)).any()
        assert (gym_next[:, 0] == mountaincar_continuous.MAX_POSITION_F32).any()
        # Gymnasium stores float32 values after every step, from either path
        assert (gym_next.astype(np.float32) == gym_next).all()
        # the goal step: 100 less the unclipped action's cost
        np.testing.assert_array_equal(
            gym_reward, np.where(gym_term, 100.0, 0.0) - actions.astype(np.float64) ** 2 * 0.1
        )
    else:
        assert not gym_term.any()
        assert (np.abs(gym_next[:, 1]) == pendulum.MAX_SPEED).any()
        assert (np.abs(gym_next[:, 0]) > math.pi).any()  # the angle is not wrapped
        assert d_r <= REWARD_TOL and float(np.abs(r_jit - gym_reward).max()) <= REWARD_TOL
        assert not_equal(r, gym_reward) <= 0.01 * N_STATES
        assert (r <= pendulum.ENV.reward_max).all()


# -- (b) whole episodes from Gymnasium's resets ----------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("policy", ["random", "controller"])
@pytest.mark.parametrize("seed", [0, 1])
def test_model_replays_gymnasium_episodes(name, policy, seed):
    """Episodes (to termination or Gymnasium's time limit: 200 pendulum steps, 999 car steps) from
    Gymnasium's resets, with random float32 actions (a third outside the bounds) or the built-in
    controller. Three replays: torch and numba each running free from the start state, and torch
    stepped from Gymnasium's state every step. Rewards and termination are compared on the way."""
    env = CONTINUOUS[name]
    module = pendulum if name == "pendulum" else mountaincar_continuous
    genv = gymnasium.make(env.gym_id)
    obs, _ = genv.reset(seed=10 * seed + 3)
    gym_s = env.get_state(genv.unwrapped)
    low, high = RESET_BOUNDS[name]
    assert ((gym_s >= low) & (gym_s <= high)).all()
    random = random_actions(env, module.EPISODE_STEPS, seed=seed)
    s, s_jit = torch.from_numpy(gym_s), gym_s.copy()
    diff = {"torch": 0.0, "numba": 0.0, "torch one-step": 0.0, "reward": 0.0}
    steps, ret, terminated, truncated = 0, 0.0, False, False
    while not (terminated or truncated):
        a = random[steps : steps + 1] if policy == "random" else module.controller(obs)
        a_t = torch.from_numpy(a)[0]
        s_tp1 = env.step(s, a_t)
        forced = env.step(torch.from_numpy(gym_s), a_t)
        s_jit_tp1 = np.array(env.jit_step(*s_jit, float(a[0])))
        r_ours = float(env.reward(s, a_t, s_tp1))
        r_jit = env.jit_reward(*s_jit, float(a[0]), *s_jit_tp1)
        obs, reward, terminated, truncated, _ = genv.step(a)
        ret += reward
        gym_s = env.get_state(genv.unwrapped)
        for key, ours in (("torch", s_tp1), ("numba", s_jit_tp1), ("torch one-step", forced)):
            diff[key] = max(diff[key], float(np.abs(np.asarray(ours) - gym_s).max()))
        diff["reward"] = max(diff["reward"], abs(r_ours - reward), abs(r_jit - reward))
        assert bool(env.terminal(s_tp1)) == env.jit_terminal(*s_jit_tp1) == terminated
        s, s_jit = s_tp1, s_jit_tp1
        steps += 1
    print(
        f"{name} {policy} seed {seed}: {steps} steps, return {ret:.3f}, terminated {terminated}, "
        "max |ours - gym|: " + ", ".join(f"{key} {value:.3e}" for key, value in diff.items())
    )
    assert diff["numba"] == 0.0  # the C library's sine and cosine, Gymnasium's expressions
    assert diff["torch"] <= REPLAY_TOL and diff["torch one-step"] <= TOL
    if name == "mountaincar_continuous":
        assert diff["torch"] == 0.0 and diff["reward"] == 0.0
        assert terminated == (policy == "controller")  # random pushes do not climb the hill
        assert steps == mountaincar_continuous.EPISODE_STEPS or terminated
    else:
        assert diff["reward"] <= REWARD_TOL
        assert steps == pendulum.EPISODE_STEPS and truncated and not terminated
    genv.close()


# -- (c) the reset distribution and Gymnasium's dtypes ---------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_reset_states_in_bounds_seeded_reproducible(name):
    env = CONTINUOUS[name]
    s = env.reset_states(5000, torch.Generator().manual_seed(3))
    assert s.shape == (5000, env.state_dim) and s.dtype == torch.float64
    low = torch.tensor(RESET_BOUNDS[name][0], dtype=torch.float64)
    high = torch.tensor(RESET_BOUNDS[name][1], dtype=torch.float64)
    assert bool(((s >= low) & (s <= high)).all())
    spread = high - low
    varies = spread > 0
    assert bool((s.amin(0)[varies] < low[varies] + 0.01 * spread[varies]).all())
    assert bool((s.amax(0)[varies] > high[varies] - 0.01 * spread[varies]).all())
    assert bool(((s.mean(0) - (low + high) / 2).abs() <= 0.02 * spread + 1e-15).all())
    assert torch.equal(s, env.reset_states(5000, torch.Generator().manual_seed(3)))
    assert not torch.equal(s, env.reset_states(5000, torch.Generator().manual_seed(4)))
    genv = gymnasium.make(env.gym_id)
    for seed in range(20):
        genv.reset(seed=seed)
        g = env.get_state(genv.unwrapped)
        assert g.shape == (env.state_dim,)
        assert ((g >= low.numpy()) & (g <= high.numpy())).all()
    genv.close()


def test_gymnasium_state_dtypes():
    """Where Gymnasium computes in float32 (the module docstrings): the car's state is float64 at
    a reset and float32 after a step; the pendulum's stays float64; NumPy 2 keeps a float32 scalar
    float32 with Python floats and compares it with a Python float cast to float32 (NEP 50)."""
    car = gymnasium.make("MountainCarContinuous-v0")
    car.reset(seed=0)
    assert car.unwrapped.state.dtype == np.float64
    car.step(np.array([0.3], dtype=np.float32))
    assert car.unwrapped.state.dtype == np.float32
    car.close()
    pend = gymnasium.make("Pendulum-v1")
    obs, _ = pend.reset(seed=0)
    assert pend.unwrapped.state.dtype == np.float64 and obs.dtype == np.float32
    pend.step(np.array([0.3], dtype=np.float32))
    assert pend.unwrapped.state.dtype == np.float64
    pend.close()
    assert car.action_space.dtype == pend.action_space.dtype == np.float32
    u = np.float32(0.7)
    assert (u * 0.0015).dtype == np.float32 and (3.0 * u).dtype == np.float32
    assert (0.001 * (u**2)).dtype == np.float32
    assert np.float32(0.45) >= 0.45 and not float(np.float32(0.45)) >= 0.45
    # so a float32 position of float32(0.45) is at the goal, in Gymnasium and here
    s = torch.tensor([mountaincar_continuous.GOAL_POSITION_F32, 0.0], dtype=torch.float64)
    assert bool(mountaincar_continuous.terminal(s))


def test_car_reset_states_are_float64_and_set_state_keeps_the_path():
    s = mountaincar_continuous.reset_states(1000, torch.Generator().manual_seed(0))
    assert not bool((s[:, 0].to(torch.float32).double() == s[:, 0]).any())  # not float32 values
    genv = gymnasium.make("MountainCarContinuous-v0")
    genv.reset(seed=0)
    for x, dtype in (([-0.5, 0.0], np.float32), ([-0.51234567891, 0.0], np.float64)):
        mountaincar_continuous.set_state(genv.unwrapped, np.array(x))
        assert genv.unwrapped.state.dtype == dtype
        np.testing.assert_array_equal(mountaincar_continuous.ENV.get_state(genv.unwrapped), x)
    genv.close()


# -- (d) batching and the numba twins --------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_torch_functions_are_batched_over_leading_dimensions(name):
    env = CONTINUOUS[name]
    d = env.state_dim
    s = torch.from_numpy(random_states(name, 15, seed=1)).reshape(3, 5, d)
    a = torch.from_numpy(random_actions(env, 15, seed=2)).reshape(3, 5)
    s_next = env.step(s, a)
    assert s_next.shape == (3, 5, d) and s_next.dtype == torch.float64
    flat_next = env.step(s.reshape(-1, d), a.reshape(-1))
    assert torch.equal(s_next.reshape(-1, d), flat_next)
    r = env.reward(s, a, s_next)
    assert r.shape == (3, 5) and r.dtype == torch.float64
    assert torch.equal(r.reshape(-1), env.reward(s.reshape(-1, d), a.reshape(-1), flat_next))
    term = env.terminal(s_next)
    assert term.shape == (3, 5) and term.dtype == torch.bool
    one = env.step(s[1, 2], a[1, 2])
    assert one.shape == (d,)
    torch.testing.assert_close(one, s_next[1, 2], rtol=0, atol=TOL)
    assert env.terminal(one).shape == () and env.reward(s[1, 2], a[1, 2], one).shape == ()
    # a float64 action is Gymnasium's float32 action: rounded first
    a64 = a.double() + 1e-12
    assert torch.equal(env.step(s, a64), s_next) and torch.equal(env.reward(s, a64, s_next), r)


@pytest.mark.parametrize("name", NAMES)
def test_numba_twins_agree_with_torch(name):
    env = CONTINUOUS[name]
    states, actions = random_states(name, 3000, seed=5), random_actions(env, 3000, seed=6)
    s_t, a_t = torch.from_numpy(states), torch.from_numpy(actions)
    ours = env.step(s_t, a_t).numpy()
    jit = jit_step_all(env, states, actions)
    print(f"{name}: {not_equal(ours, jit)} of {len(states)} states not bit-equal torch - numba")
    np.testing.assert_allclose(ours, jit, rtol=0, atol=TOL)
    assert not_equal(ours, jit) <= 0.05 * len(states)
    r_jit = [env.jit_reward(*states[i], float(actions[i]), *jit[i]) for i in range(len(jit))]
    np.testing.assert_array_equal(r_jit, env.reward(s_t, a_t, torch.from_numpy(jit)).numpy())
    term = np.array([env.jit_terminal(*s) for s in states])
    np.testing.assert_array_equal(term, env.terminal(s_t).numpy())
    assert isinstance(env.jit_terminal(*states[0]), bool)
    assert isinstance(env.jit_reward(*states[0], 0.0, *jit[0]), float)


# -- (e) the interface and the registry ------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_interface_matches_gymnasium(name):
    env = CONTINUOUS[name]
    assert env.name == name and env.continuous and env.equations and not env.observed
    assert env.periodic == ()  # see pendulum's module docstring
    genv = gymnasium.make(env.gym_id)
    genv.reset(seed=0)
    assert genv.action_space.shape == (1,) and len(env.action_names) == 1
    assert env.action_bounds == (float(genv.action_space.low[0]), float(genv.action_space.high[0]))
    with pytest.raises(ValueError, match="continuous"):
        _ = env.n_actions
    x = random_states(name, 1, seed=9)[0]
    env.set_state(genv.unwrapped, x)
    np.testing.assert_array_equal(env.get_state(genv.unwrapped), x)
    genv.close()
    probe = env.probe.states(11)
    assert probe.shape == (11, 2) and bool(torch.isfinite(env.step(probe, torch.zeros(11))).all())


def test_registered_as_their_grid_views():
    """The box definitions stay apart (CONTINUOUS); the method, the configs and ``get`` see each
    one's grid view (GRIDDED: a discrete env of 21 candidate actions)."""
    assert set(CONTINUOUS) == {"pendulum", "mountaincar_continuous"} == set(envs.GRIDDED)
    assert not set(CONTINUOUS) & (set(envs.ENVS) | set(envs.OBSERVED))
    assert set(CONTINUOUS) <= set(envs.NAMES)
    assert set(CONTINUOUS) <= {p.stem for p in (ROOT / "conf" / "env").glob("*.yaml")}
    for name in envs.ENVS:
        env = envs.get(name)
        assert not env.continuous and env.action_bounds is None and env.action_values is None
        assert env.n_actions == len(env.action_names)
    for name in CONTINUOUS:
        view = envs.get(name)
        assert view is envs.GRIDDED[name] and not view.continuous and view.n_actions == 21
        assert view.action_values[0] == CONTINUOUS[name].action_bounds[0]
        assert view.action_values[-1] == CONTINUOUS[name].action_bounds[1]
    assert CONTINUOUS["pendulum"].reward_max == 0.0
    assert CONTINUOUS["mountaincar_continuous"].reward_max == 100.0


def test_env_validates_action_bounds():
    base = pendulum.ENV
    fields = {k: getattr(base, k) for k in base.__dataclass_fields__}
    for bounds in ((2.0, -2.0), (1.0, 1.0), (0.0, math.inf), (0.0,)):
        with pytest.raises(ValueError, match="action_bounds"):
            Env(**{**fields, "action_bounds": bounds})
    with pytest.raises(ValueError, match="one name"):
        Env(**{**fields, "action_names": ("a", "b")})


# -- (f) hand values -------------------------------------------------------------------------------
def test_pendulum_hand_values():
    up = torch.zeros(2, dtype=torch.float64)
    assert pendulum.step(up, torch.tensor(0.0)).tolist() == [0.0, 0.0]  # upright at rest stays
    assert float(pendulum.reward(up, torch.tensor(0.0), up)) == 0.0  # the reward's maximum
    # a torque beyond 2 is 2
    s = torch.tensor([[1.0, 0.5]], dtype=torch.float64)
    assert torch.equal(pendulum.step(s, torch.tensor([7.0])), pendulum.step(s, torch.tensor([2.0])))
    assert torch.equal(
        pendulum.reward(s, torch.tensor([-7.0]), s), pendulum.reward(s, torch.tensor([-2.0]), s)
    )
    # the cost wraps the angle: a whole turn costs nothing more
    turned = s + torch.tensor([2 * math.pi, 0.0], dtype=torch.float64)
    torch.testing.assert_close(
        pendulum.reward(turned, torch.tensor([1.0]), turned),
        pendulum.reward(s, torch.tensor([1.0]), s),
        rtol=0,
        atol=1e-14,
    )
    # hanging down, still, full torque: the worst cost of the angle, pi^2, and 0.001 * 4
    down = torch.tensor([math.pi, 0.0], dtype=torch.float64)
    r = float(pendulum.reward(down, torch.tensor(2.0), down))
    assert abs(r - -(math.pi**2 + 0.004)) < 1e-9
    np.testing.assert_allclose(pendulum.lqr_gain(), pendulum.LQR_GAIN, rtol=0, atol=1e-7)


def test_car_hand_values():
    f32 = mountaincar_continuous.GOAL_POSITION_F32
    cases = {(0.45, 0.0): True, (f32, 0.0): True, (0.6, 0.07): True, (0.5, -1e-9): False,
             (0.4499, 0.01): False, (-1.2, 0.0): False}  # fmt: skip
    s = torch.tensor(list(cases), dtype=torch.float64)
    assert mountaincar_continuous.terminal(s).tolist() == list(cases.values())
    assert [mountaincar_continuous.terminal_nb(*row) for row in s.numpy()] == list(cases.values())
    r = mountaincar_continuous.reward(s, torch.full((len(s),), 2.0), s)
    assert r.tolist() == [(100.0 if t else 0.0) - 0.4 for t in cases.values()]  # unclipped 2


# -- (g) success and the controllers, in Gymnasium itself -----------------------------------------
def test_success_functions():
    t = np.arange(200)
    settled = np.where(t < 150, 3.0, 0.05)  # upright from step 150 on
    assert pendulum.success(settled + 2 * math.pi * 3, np.zeros(200))  # whole turns allowed
    assert not pendulum.success(np.where(t < 151, 3.0, 0.05), np.zeros(200))
    assert not pendulum.success(settled, np.where(t == 199, 0.6, 0.0))
    batch = pendulum.success(np.stack([settled, settled]), np.stack([np.zeros(200), 0.5 + t * 0]))
    assert batch.tolist() == [True, False]
    with pytest.raises(ValueError):
        pendulum.success(np.zeros(49), np.zeros(49))
    p = np.linspace(-0.5, 0.46, 100)
    assert mountaincar_continuous.success(p, np.full(100, 0.01))
    assert not mountaincar_continuous.success(p, np.full(100, -0.01))
    late = np.concatenate([np.zeros(999), [0.5]])  # the goal on step 1000: too late
    assert not mountaincar_continuous.success(late, np.zeros(1000))


def run_controller(name: str, seed: int):
    """One Gymnasium episode of the built-in controller from ``reset(seed=seed)``: (states along
    it (T, 2), return, terminated)."""
    env = CONTINUOUS[name]
    module = pendulum if name == "pendulum" else mountaincar_continuous
    genv = gymnasium.make(env.gym_id)
    obs, _ = genv.reset(seed=seed)
    low, high = env.action_bounds
    states, ret, terminated, truncated = [], 0.0, False, False
    while not (terminated or truncated):
        a = module.controller(obs)
        assert a.shape == (1,) and a.dtype == np.float32 and low <= a[0] <= high
        obs, r, terminated, truncated, _ = genv.step(a)
        states.append(env.get_state(genv.unwrapped))
        ret += r
    genv.close()
    return np.array(states), ret, terminated


def test_pendulum_controller_swings_up_in_gymnasium():
    results = [run_controller("pendulum", seed) for seed in range(100)]
    ok = [bool(pendulum.success(s[:, 0], s[:, 1])) for s, _, _ in results]
    returns = [ret for _, ret, _ in results]
    print(
        f"pendulum controller: {sum(ok)} / 100 upright and still, mean return "
        f"{np.mean(returns):.1f} +- {np.std(returns):.1f}"
    )
    assert all(len(s) == pendulum.EPISODE_STEPS for s, _, _ in results)
    assert sum(ok) >= 95
    # batched over observations
    obs = np.random.default_rng(0).uniform(-8, 8, size=(4, 5, 3)).astype(np.float32)
    a = pendulum.controller(obs)
    assert a.shape == (4, 5, 1) and a.dtype == np.float32 and (np.abs(a) <= 2).all()


def test_car_controller_reaches_the_goal_in_gymnasium():
    results = [run_controller("mountaincar_continuous", seed) for seed in range(100)]
    ok = [bool(mountaincar_continuous.success(s[:, 0], s[:, 1])) for s, _, _ in results]
    returns = [ret for _, ret, _ in results]
    lengths = [len(s) for s, _, _ in results]
    print(
        f"car controller: {sum(ok)} / 100 at the goal, mean return {np.mean(returns):.2f} +- "
        f"{np.std(returns):.2f}, {np.mean(lengths):.1f} steps (max {max(lengths)})"
    )
    assert ok == [term for _, _, term in results]  # success() is Gymnasium's termination
    assert sum(ok) == 100
    a = mountaincar_continuous.controller(np.array([[-0.5, 0.0], [-0.5, 0.01], [0.1, -0.02]]))
    assert a.dtype == np.float32 and a[:, 0].tolist() == [-1.0, 1.0, -1.0]
