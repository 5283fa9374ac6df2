"""Cart-pole (Gymnasium ``CartPole-v1``): batched dynamics, the paper's reward, termination.

All torch functions are pure and batched over leading dimensions; states are float64 tensors
``(..., 4)`` ordered ``(x, x_dot, theta, theta_dot)``; actions are integer tensors ``(...)`` with
0 = push left, 1 = push right. The physical constants live here once (they are the environment's
definition, not experiment settings). The ``*_nb`` functions are the compiled twins used by
:mod:`qmax.compiled.kernels` (the same expressions, one state at a time).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from qmax.envs.base import Env, Probe, set_state_of, state_of

GRAVITY = 9.8
MASS_CART = 1.0
MASS_POLE = 0.1
TOTAL_MASS = MASS_POLE + MASS_CART
HALF_LENGTH = 0.5  # Gymnasium's `length`: half the pole's length
POLEMASS_LENGTH = MASS_POLE * HALF_LENGTH
FORCE_MAG = 10.0
TAU = 0.02  # seconds between state updates (explicit Euler)
X_THRESHOLD = 2.4
THETA_THRESHOLD = 12 * 2 * math.pi / 360  # 0.20944 rad
REWARD_THETA_SCALE = 0.2095  # the paper's reward normalises theta by 0.2095, not 12 deg
RESET_BOUND = 0.05  # CartPole-v1 reset: uniform(-0.05, 0.05) per state variable

REWARD_DEFINITION = "r = (1 - (x/2.4)^2 + 1 - (theta/0.2095)^2) / 2 on s_tp1"


def step(s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """One explicit-Euler step of the cart-pole, exactly as Gymnasium's ``CartPole-v1``.

    ``F = +10 if a = 1 else -10``;
    ``tmp = (F + m_p l theta_dot^2 sin theta) / (m_c + m_p)``;
    ``theta_acc = (g sin theta - cos theta tmp) / (l (4/3 - m_p cos^2 theta / (m_c + m_p)))``;
    ``x_acc = tmp - m_p l theta_acc cos theta / (m_c + m_p)``;
    then ``x += tau x_dot, x_dot += tau x_acc, theta += tau theta_dot, theta_dot += tau theta_acc``.

    s_t: (..., 4) float64; a_t: (...) integer or bool. Returns s_tp1: (..., 4).
    """
    x, x_dot, theta, theta_dot = s_t.unbind(-1)
    force = torch.where(a_t.bool(), FORCE_MAG, -FORCE_MAG).to(s_t.dtype)
    costheta = torch.cos(theta)
    sintheta = torch.sin(theta)
    temp = (force + POLEMASS_LENGTH * theta_dot.square() * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * costheta.square() / TOTAL_MASS)
    )
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    return torch.stack(
        (x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc),
        dim=-1,
    )


def reward(s_tp1: torch.Tensor) -> torch.Tensor:
    """The paper's reward on the next state: ``r = (1 - (x/2.4)^2 + 1 - (theta/0.2095)^2) / 2``.

    s_tp1: (..., 4). Returns (...). It is 1 at the origin and about 0 at the termination bounds.
    """
    x = s_tp1[..., 0]
    theta = s_tp1[..., 2]
    return (2.0 - (x / X_THRESHOLD).square() - (theta / REWARD_THETA_SCALE).square()) / 2.0


def terminal(s: torch.Tensor) -> torch.Tensor:
    """Termination of ``CartPole-v1``: ``|x| > 2.4`` or ``|theta| > 12 deg``. (..., 4) -> (...) bool."""
    return (s[..., 0].abs() > X_THRESHOLD) | (s[..., 2].abs() > THETA_THRESHOLD)


def reset_states(n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` start states from CartPole-v1's reset distribution, uniform(-0.05, 0.05)^4. (n, 4)."""
    u = torch.rand((n, 4), generator=generator, dtype=torch.float64)
    return (2.0 * u - 1.0) * RESET_BOUND


# -- compiled twins (numba): one state as 4 floats, the next state returned as a tuple -----------
@njit(cache=True, nogil=True, fastmath=False)
def prepare_nb(x, x_dot, theta, theta_dot):
    """What :func:`step_prepared_nb` needs that no action changes: ``(sin theta, cos theta)``."""
    return math.sin(theta), math.cos(theta)


@njit(cache=True, nogil=True, fastmath=False)
def step_prepared_nb(x, x_dot, theta, theta_dot, a, prepared):
    """:func:`step` for one state, given ``prepared = prepare_nb(state)``: the next state."""
    sintheta, costheta = prepared
    force = FORCE_MAG if a == 1 else -FORCE_MAG
    temp = (force + POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / TOTAL_MASS)
    )
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    return (
        x + TAU * x_dot,
        x_dot + TAU * xacc,
        theta + TAU * theta_dot,
        theta_dot + TAU * thetaacc,
    )


@njit(cache=True, nogil=True, fastmath=False)
def step_nb(x, x_dot, theta, theta_dot, a):
    """:func:`step` for one state: ``(x, x_dot, theta, theta_dot)`` of the next."""
    prepared = prepare_nb(x, x_dot, theta, theta_dot)
    return step_prepared_nb(x, x_dot, theta, theta_dot, a, prepared)


@njit(cache=True, nogil=True, fastmath=False)
def reward_nb(x, x_dot, theta, theta_dot, a, x_next, x_dot_next, theta_next, theta_dot_next):
    """:func:`reward` of one transition (it depends on the next state only)."""
    xs = x_next / X_THRESHOLD
    ts = theta_next / REWARD_THETA_SCALE
    return (2.0 - xs * xs - ts * ts) / 2.0


@njit(cache=True, nogil=True, fastmath=False)
def terminal_nb(x, x_dot, theta, theta_dot):
    """:func:`terminal` of one state."""
    return abs(x) > X_THRESHOLD or abs(theta) > THETA_THRESHOLD


def _set_state(env, s: np.ndarray) -> None:
    set_state_of(env, s)
    env.steps_beyond_terminated = None  # a fresh step, whatever came before


ENV = Env(
    name="cartpole",
    gym_id="CartPole-v1",
    state_names=("x", "x_dot", "theta", "theta_dot"),
    action_names=("push left", "push right"),
    success="survive",
    reward_definition=REWARD_DEFINITION,
    step=step,
    reward=lambda s_t, a_t, s_tp1: reward(s_tp1),
    terminal=terminal,
    reset_states=reset_states,
    probe=Probe(
        variable=2,
        low=-REWARD_THETA_SCALE,
        high=REWARD_THETA_SCALE,
        fixed=(0.0, 0.0, 0.0, 0.0),
        label="pole angle theta (rad)",
    ),
    get_state=state_of,
    set_state=_set_state,
    jit_step=step_nb,
    jit_reward=reward_nb,
    jit_prepare=prepare_nb,
    jit_step_prepared=step_prepared_nb,
    jit_terminal=terminal_nb,
    reward_max=1.0,  # the paper's reward: 1 at the origin, less elsewhere
)
