"""Batched cart-pole dynamics, the paper's reward and termination (Gymnasium ``CartPole-v1``).

All functions are pure and batched over leading dimensions; states are float64 tensors
``(..., 4)`` ordered ``(x, x_dot, theta, theta_dot)``; actions are integer tensors ``(...)`` with
0 = push left, 1 = push right. The physical constants live here once (they are the environment's
definition, not experiment settings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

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


@dataclass(frozen=True)
class Transition:
    """What a transition model returns for a batch of ``(s_t, a_t)``."""

    s_tp1: torch.Tensor  # (N, 4) float64
    r_t: torch.Tensor  # (N,) float64, reward of the transition, computed on s_tp1
    terminal_t: torch.Tensor  # (N,) bool, s_tp1 is terminal


class TrueModel:
    """The true cart-pole equations as a transition model ``M`` with reward ``R``.

    A transition model is any callable ``model(s_t, a_t) -> Transition``; rollouts and the
    evaluator only see that interface, so a learned model can stand in for this one.
    """

    name = "true"

    def __call__(self, s_t: torch.Tensor, a_t: torch.Tensor) -> Transition:
        s_tp1 = step(s_t, a_t)
        return Transition(s_tp1=s_tp1, r_t=reward(s_tp1), terminal_t=terminal(s_tp1))


def reset_states(n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` start states from CartPole-v1's reset distribution, uniform(-0.05, 0.05)^4. (n, 4)."""
    u = torch.rand((n, 4), generator=generator, dtype=torch.float64)
    return (2.0 * u - 1.0) * RESET_BOUND
