"""Pendulum (Gymnasium ``Pendulum-v1``): batched dynamics, Gymnasium's reward, a swing-up
controller.

All torch functions are pure and batched over leading dimensions; states are float64 tensors
``(..., 2)`` ordered ``(th, thdot)``: the angle from upright (counter-clockwise, **unbounded**:
Gymnasium never wraps it, only its cost does) and the angular velocity; actions are float tensors
``(...)``: the torque ``u``, a box action in ``[-2, 2]``. The ``*_nb`` functions are the compiled
twins (the same expressions, one state at a time).

Dynamics (``g = 10``, ``m = l = 1``, ``dt = 0.05``; semi-implicit Euler, as Gymnasium)::

    u'      = clip(float32(u), -2, 2)
    thdot'  = clip(thdot + (3 g / (2 l) sin th + float32(3 / (m l^2) u')) dt, -8, 8)
    th'     = th + thdot' dt
    r       = -(normalize(th)^2 + 0.1 thdot^2 + 0.001 u'^2),  normalize(x) = (x + pi) mod 2 pi - pi

The reward is charged on the state the step starts from and the clipped torque; it is at most 0
(upright, still, no torque). The pendulum never terminates: Gymnasium cuts its episodes at 200
steps (a time limit, not a terminal).

Precision. Gymnasium's state is float64 (its reset draws a float64 array, its step stores
``np.array([newth, newthdot])`` of float64 scalars); only the observation is float32. The action
space is float32, and under NumPy 2's promotion rules (NEP 50: a NumPy float32 with a Python float
stays float32) the torque is float32 wherever it meets Python floats:

* ``np.clip(u, -2.0, 2.0)[0]`` is a float32 scalar (exact: a clamp);
* ``3.0 / (m * l**2) * u`` is float32: ``float32(3 u')``, rounded once, then promoted to float64
  when added to ``15 * np.sin(th)``; the rest of the step is float64;
* the cost's ``0.001 * (u**2)`` is float32: ``float32(float32(0.001) * u'^2)``, then added to
  the float64 ``normalize(th)**2 + 0.1 * thdot**2``.

Here an action is first rounded to float32 (Gymnasium's action, ``action_space.sample()`` or a
float32 array; a float64 array given to Gymnasium would make its step all float64), and the
float32 operations are float64 operations rounded through float32 at the same points
(``.to(torch.float32)``; a single ``+``, ``-`` or ``*`` of float32 values done in float64 and
rounded once is the float32 result, since 53 >= 2 * 24 + 2 bits). So the step agrees with
Gymnasium's to the last bit where the sines do: numba's ``math.sin`` is the C library's, as NumPy's
scalar ``np.sin``; torch's vectorised sine differs by an ulp now and then. The reward agrees
to within 1e-9 (measured on the tests' 10,000 random transitions: 5.8e-11 at most, 8 not
bit-equal), not bit for bit: Gymnasium squares with ``**`` on NumPy scalars, i.e. the C
library's ``pow``/``powf``, which glibc (2.36 here) does not round correctly in ~0.1 % of cases
(1 ulp of the square; for the float32 torque square that is ~5e-10 after the ``0.001``); here
squares are products, correctly rounded, as NumPy's own array power computes them. Bits of
Gymnasium's reward thus depend on the platform's libm; the state does not.

Success (a controls engineer's; Gymnasium's ``Pendulum-v1`` has no ``reward_threshold``): over a
200-step episode the pendulum ends upright and still, ``|normalize(th)| < 0.1`` rad and
``|thdot| < 0.5`` rad/s in each of the last 50 states (:func:`success`).

The swing-up :func:`controller` pumps energy far from the top and hands over to an LQR near it
(derivation in its docstring).

Not declared ``periodic``: the learned model's angle handling (``dynamics.angles=sincos``) wraps
its next state into ``[-pi, pi)``, which this state never is (``th`` winds on), so a learned
rollout would leave the chart of the data and of these equations.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from qmax.envs import grid
from qmax.envs.base import Env, Probe, set_state_of, state_of

G = 10.0  # Pendulum-v1's default g
MASS = 1.0
LENGTH = 1.0
DT = 0.05
MAX_SPEED = 8.0  # |thdot| <= 8 (Gymnasium's int 8)
MAX_TORQUE = 2.0
GRAVITY_GAIN = 3 * G / (2 * LENGTH)  # 15.0, Gymnasium's 3 * g / (2 * l), left to right
TORQUE_GAIN = 3.0 / (MASS * LENGTH**2)  # 3.0
TORQUE_COST = 0.001  # Python float; meets the float32 square as float32(0.001)
TORQUE_COST_F32 = float(np.float32(TORQUE_COST))
RESET_ANGLE = math.pi  # reset: th uniform(-pi, pi), thdot uniform(-1, 1)
RESET_VELOCITY = 1.0
TWO_PI = 2 * math.pi  # Gymnasium's 2 * np.pi

EPISODE_STEPS = 200  # Gymnasium's time limit
SETTLE_STEPS = 50  # success: upright and still over the last 50 states of the episode
ANGLE_TOL = 0.1  # rad
VELOCITY_TOL = 0.5  # rad/s

REWARD_DEFINITION = (
    "r = -(normalize(th)^2 + 0.1 thdot^2 + 0.001 u^2), u the clipped torque (Gymnasium)"
)


def _f32(x: torch.Tensor) -> torch.Tensor:
    """``x`` rounded to float32 and back: a float32 operation's result from its float64 one."""
    return x.to(torch.float32).to(x.dtype)


def torque(a_t: torch.Tensor) -> torch.Tensor:
    """Gymnasium's torque from an action: ``clip(float32(a), -2, 2)`` as float64, (...)."""
    return _f32(a_t.to(torch.float64)).clamp(-MAX_TORQUE, MAX_TORQUE)


def angle_normalize(th: torch.Tensor) -> torch.Tensor:
    """Gymnasium's ``((th + pi) % (2 pi)) - pi``, into ``[-pi, pi)``: NumPy's float modulo
    (``fmod``, plus the divisor where the remainder is negative), exact."""
    y = th + math.pi
    m = torch.fmod(y, TWO_PI)
    m = torch.where(m < 0, m + TWO_PI, m)
    return m - math.pi


def step(s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """One step of ``Pendulum-v1``, as Gymnasium's (module docstring):
    ``thdot' = clip(thdot + (15 sin th + float32(3 u')) dt, -8, 8)``, ``th' = th + thdot' dt``.

    s_t: (..., 2) float64; a_t: (...) float (the torque, clipped to [-2, 2]). Returns (..., 2).
    """
    th, thdot = s_t.unbind(-1)
    u = torque(a_t)
    thdot_tp1 = thdot + (GRAVITY_GAIN * torch.sin(th) + _f32(TORQUE_GAIN * u)) * DT
    thdot_tp1 = thdot_tp1.clamp(-MAX_SPEED, MAX_SPEED)
    th_tp1 = th + thdot_tp1 * DT
    return torch.stack((th_tp1, thdot_tp1), dim=-1)


def reward(s_t: torch.Tensor, a_t: torch.Tensor, s_tp1: torch.Tensor) -> torch.Tensor:
    """Gymnasium's reward, on the state the step starts from:
    ``-(normalize(th)^2 + 0.1 thdot^2 + float32(float32(0.001) float32(u'^2)))``. Returns (...)."""
    th, thdot = s_t.unbind(-1)
    u = torque(a_t)
    a = angle_normalize(th)
    torque_cost = _f32(TORQUE_COST_F32 * _f32(u * u))
    return -(a * a + 0.1 * (thdot * thdot) + torque_cost)


def terminal(s: torch.Tensor) -> torch.Tensor:
    """Never: the pendulum has no terminal state (only the 200-step time limit).
    (..., 2) -> (...)."""
    return torch.zeros(s.shape[:-1], dtype=torch.bool, device=s.device)


def reset_states(n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` start states of Pendulum-v1: th uniform(-pi, pi), thdot uniform(-1, 1). (n, 2)."""
    u = torch.rand((n, 2), generator=generator, dtype=torch.float64)
    high = torch.tensor([RESET_ANGLE, RESET_VELOCITY], dtype=torch.float64)
    return -high + (high - -high) * u  # numpy's uniform: low + (high - low) u


# -- compiled twins (numba): one state as 2 floats, the next state returned as a tuple -----------
@njit(cache=True, nogil=True, fastmath=False)
def _f32_nb(x):
    return np.float64(np.float32(x))


@njit(cache=True, nogil=True, fastmath=False)
def step_nb(th, thdot, a):
    """:func:`step` for one state: ``(th, thdot)`` of the next."""
    u = min(max(_f32_nb(a), -MAX_TORQUE), MAX_TORQUE)
    thdot_next = thdot + (GRAVITY_GAIN * math.sin(th) + _f32_nb(TORQUE_GAIN * u)) * DT
    thdot_next = min(max(thdot_next, -MAX_SPEED), MAX_SPEED)  # np.clip
    return th + thdot_next * DT, thdot_next


@njit(cache=True, nogil=True, fastmath=False)
def reward_nb(th, thdot, a, th_next, thdot_next):
    """:func:`reward` of one transition."""
    u = min(max(_f32_nb(a), -MAX_TORQUE), MAX_TORQUE)
    x = ((th + math.pi) % TWO_PI) - math.pi  # Python's float modulo, as NumPy's
    return -(x * x + 0.1 * (thdot * thdot) + _f32_nb(TORQUE_COST_F32 * _f32_nb(u * u)))


@njit(cache=True, nogil=True, fastmath=False)
def terminal_nb(th, thdot):
    """:func:`terminal` of one state: never."""
    return False


# -- success and a controller (NumPy: Gymnasium's own episodes) -----------------------------------
def success(angles: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """Whether an episode ends upright and still: ``|normalize(th)| < 0.1`` and ``|thdot| < 0.5``
    in each of its last 50 states.

    angles, velocities: (..., T) the internal state along the episode (the states after each of
    its T steps; T = 200 for a Gymnasium episode, at least 50). Returns (...) bool.
    """
    angles, velocities = np.asarray(angles), np.asarray(velocities)
    if angles.shape != velocities.shape or angles.shape[-1] < SETTLE_STEPS:
        raise ValueError(
            f"success needs angles and velocities of one shape (..., T >= {SETTLE_STEPS}), got "
            f"{angles.shape} and {velocities.shape}"
        )
    th = ((angles[..., -SETTLE_STEPS:] + np.pi) % (2 * np.pi)) - np.pi
    still = np.abs(velocities[..., -SETTLE_STEPS:]) < VELOCITY_TOL
    return ((np.abs(th) < ANGLE_TOL) & still).all(-1)


# LQR gain of the step linearised at the top, x = (th, thdot), u = -K x (see controller)
LQR_GAIN = (19.69321655, 5.26250008)
ENERGY_GAIN = 1.0  # k_E: torque per unit of energy missing, times sign(thdot)
# the LQR takes over where the full torque outweighs gravity: 3 u_max > 15 sin th
HANDOVER_ANGLE = 0.4  # rad (asin(6 / 15) = 0.4115)


def lqr_gain(q=(1.0, 0.1), r=0.001, iterations=2000) -> np.ndarray:
    """The LQR gain ``K`` (2,) of the pendulum's step linearised at the top, by iterating the
    discrete Riccati equation ``P = Q + A'P(A - B K)``, ``K = (R + B'P B)^-1 B'P A`` from ``P = Q``.

    ``sin th ~ th`` in the semi-implicit step gives ``x' = A x + B u`` with
    ``A = [[1 + 15 dt^2, dt], [15 dt, 1]]``, ``B = [3 dt^2, 3 dt]``; ``Q = diag(q)`` and ``R = r``
    default to Gymnasium's own cost weights (``th^2 + 0.1 thdot^2 + 0.001 u^2``).
    """
    a = np.array([[1 + GRAVITY_GAIN * DT * DT, DT], [GRAVITY_GAIN * DT, 1.0]])
    b = np.array([[TORQUE_GAIN * DT * DT], [TORQUE_GAIN * DT]])
    qm, rm = np.diag(q), np.array([[r]])
    p = qm
    for _ in range(iterations):
        k = np.linalg.solve(rm + b.T @ p @ b, b.T @ p @ a)
        p = qm + a.T @ p @ (a - b @ k)
    return k[0]


def controller(obs: np.ndarray) -> np.ndarray:
    """A swing-up controller of Gymnasium's observation ``(cos th, sin th, thdot)`` (..., 3):
    the torque (..., 1) float32 in ``[-2, 2]`` (Gymnasium's action shape).

    Far from the top it shapes the energy ``E = thdot^2 / 2 + 15 (cos th - 1)`` (0 upright and
    still, -30 hanging still), whose rate is ``dE/dt = 3 u thdot`` (``thddot = 15 sin th + 3 u``):
    ``u = clip(k_E (0 - E) sign(thdot), -2, 2)`` (sign 1 at thdot = 0, to leave the bottom) pumps
    energy in below the top's level and out above it, so the swing approaches the upright orbit.
    Where ``|th| < 0.4`` rad, the angles at which the full torque outweighs gravity
    (``3 u_max = 6 > 15 sin th``), ``u = clip(-K x, -2, 2)``, ``K`` the LQR gain of the linearised
    step with Gymnasium's cost weights (:func:`lqr_gain`: ``K = (19.69, 5.26)``).
    """
    obs = np.asarray(obs, dtype=np.float64)
    cos, sin, thdot = obs[..., 0], obs[..., 1], obs[..., 2]
    th = np.arctan2(sin, cos)  # in [-pi, pi]
    energy = 0.5 * thdot * thdot + GRAVITY_GAIN * (cos - 1.0)
    pump = ENERGY_GAIN * (0.0 - energy) * np.where(thdot >= 0, 1.0, -1.0)
    lqr = -(LQR_GAIN[0] * th + LQR_GAIN[1] * thdot)
    u = np.where(np.abs(th) < HANDOVER_ANGLE, lqr, pump)
    return np.clip(u, -MAX_TORQUE, MAX_TORQUE).astype(np.float32)[..., None]


ENV = Env(
    name="pendulum",
    gym_id="Pendulum-v1",
    state_names=("th", "thdot"),
    action_names=("torque",),
    success="upright",
    reward_definition=REWARD_DEFINITION,
    step=step,
    reward=reward,
    terminal=terminal,
    reset_states=reset_states,
    probe=Probe(variable=0, low=-math.pi, high=math.pi, fixed=(0.0, 0.0), label="angle (rad)"),
    get_state=state_of,
    set_state=set_state_of,
    jit_step=step_nb,
    jit_reward=reward_nb,
    jit_terminal=terminal_nb,
    reward_max=0.0,  # upright, still, no torque
    # Gymnasium's observation (cos th, sin th, thdot) -> (atan2, thdot) up to whole turns; no
    # such conversion in qmax.interop.export yet
    observation="pendulum",
    action_bounds=(-MAX_TORQUE, MAX_TORQUE),
    settled=lambda s: settled(s),
    settle_steps=SETTLE_STEPS,
)


# -- the method's view: a grid of torques (qmax.envs.grid) ----------------------------------------
# The grid view wraps the angle into [-pi, pi) after every step (Gymnasium's angle_normalize): the
# physics is unchanged (the step and the cost see th only through sin th and normalize(th), both
# 2 pi-periodic), and the method's state stays on one chart, so a Q-network sees one upright
# angle and the learned model takes th as an angle (periodic). The next state then agrees with
# Gymnasium's to the rounding of th - 2 pi k, not bit for bit.
GRID = grid.values(ENV.action_bounds)  # 21 torques -2.0, -1.8, .., 2.0 (as float32)


def grid_step(s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """:func:`step` at the grid torque ``GRID[a]`` (a real index: interpolated,
    :func:`qmax.envs.grid.at_index`), the angle wrapped into ``[-pi, pi)``."""
    s = step(s_t, grid.at_index(torch.from_numpy(GRID), a_t))
    return torch.stack((angle_normalize(s[..., 0]), s[..., 1]), dim=-1)


def settled(s: torch.Tensor) -> torch.Tensor:
    """Upright and still: ``|normalize(th)| < 0.1`` and ``|thdot| < 0.5``. (..., 2) -> (...)."""
    return (angle_normalize(s[..., 0]).abs() < ANGLE_TOL) & (s[..., 1].abs() < VELOCITY_TOL)


def wrapped_state_of(env) -> np.ndarray:
    """Gymnasium's pendulum state with the angle wrapped into ``[-pi, pi)``: (2,) float64."""
    th, thdot = state_of(env)
    return np.array([((th + math.pi) % TWO_PI) - math.pi, thdot])


@njit(cache=True, nogil=True, fastmath=False)
def grid_step_nb(th, thdot, a):
    """:func:`grid_step` for one state."""
    th_next, thdot_next = step_nb(th, thdot, GRID[a])
    return ((th_next + math.pi) % TWO_PI) - math.pi, thdot_next


@njit(cache=True, nogil=True, fastmath=False)
def box_step_nb(th, thdot, u):
    """:func:`grid_step_nb` at the box torque ``u`` (an actor's interpolated candidate)."""
    th_next, thdot_next = step_nb(th, thdot, u)
    return ((th_next + math.pi) % TWO_PI) - math.pi, thdot_next


@njit(cache=True, nogil=True, fastmath=False)
def grid_reward_nb(th, thdot, a, th_next, thdot_next):
    """:func:`reward_nb` at the grid torque ``GRID[a]``."""
    return reward_nb(th, thdot, GRID[a], th_next, thdot_next)


ON_GRID = grid.view(
    ENV,
    GRID,
    step=grid_step,
    jit_step=grid_step_nb,
    jit_reward=grid_reward_nb,
    jit_terminal=terminal_nb,
    jit_box_step=box_step_nb,
    jit_box_reward=reward_nb,
    get_state=wrapped_state_of,
    periodic=(0,),
)
