"""Mountain car (Gymnasium ``MountainCar-v0``): batched dynamics, Gymnasium's reward, termination.

All torch functions are pure and batched over leading dimensions; states are float64 tensors
``(..., 2)`` ordered ``(position, velocity)``; actions are integer tensors ``(...)``: 0 = push
left, 1 = no push, 2 = push right. The ``*_nb`` functions are the compiled twins used by
:mod:`qmax.compiled.kernels` (the same expressions, one state at a time).

Precision: Gymnasium computes in float64. Its reset state is ``np.array([uniform(-0.6, -0.4),
0])``, a float64 array; ``step`` unpacks it into NumPy float64 scalars, adds
``(action - 1) * force + math.cos(3 * position) * (-gravity)`` (Python floats, ``math.cos`` is the
C library's), clips with ``np.clip`` (float64 scalars) and stores the tuple
``(position, velocity)`` of float64 scalars (the velocity becomes the integer 0 at the left wall).
Only the returned observation, and the observation space, are float32. So the state here is
float64 with Gymnasium's expressions in Gymnasium's order, and it agrees with Gymnasium to the
last bit where the cosines do (numba's ``math.cos`` is the C library's; torch's vectorised cosine
differs from it by an ulp now and then).
"""

from __future__ import annotations

import math

import torch
from numba import njit

from qmax.envs.base import Env, Probe, set_state_of, state_of

MIN_POSITION = -1.2
MAX_POSITION = 0.6
MAX_SPEED = 0.07
GOAL_POSITION = 0.5
GOAL_VELOCITY = 0.0  # MountainCar-v0's default goal_velocity=0
FORCE = 0.001
GRAVITY = 0.0025
RESET_LOW = -0.6  # MountainCar-v0 reset: position uniform(-0.6, -0.4), velocity 0
RESET_HIGH = -0.4

REWARD_DEFINITION = "r = -1 on every step, the terminal one included (Gymnasium)"


def step(s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """One step of ``MountainCar-v0``, exactly as Gymnasium's.

    ``velocity += (a - 1) force + cos(3 position) (-gravity)``, clipped to ``+-0.07``;
    ``position += velocity``, clipped to ``[-1.2, 0.6]``; the velocity is set to 0 where the car
    stands at the left wall (``position == -1.2``) moving left.

    s_t: (..., 2) float64; a_t: (...) integer in {0, 1, 2}. Returns s_tp1: (..., 2).
    """
    position, velocity = s_t.unbind(-1)
    push = (a_t.to(s_t.dtype) - 1) * FORCE
    velocity = velocity + (push + torch.cos(3 * position) * (-GRAVITY))
    velocity = velocity.clamp(-MAX_SPEED, MAX_SPEED)
    position = position + velocity
    position = position.clamp(MIN_POSITION, MAX_POSITION)
    velocity = torch.where((position == MIN_POSITION) & (velocity < 0), 0.0, velocity)
    return torch.stack((position, velocity), dim=-1)


def terminal(s: torch.Tensor) -> torch.Tensor:
    """The goal of ``MountainCar-v0``: ``position >= 0.5 and velocity >= 0``. (..., 2) -> (...)."""
    return (s[..., 0] >= GOAL_POSITION) & (s[..., 1] >= GOAL_VELOCITY)


def reward(s_t: torch.Tensor, a_t: torch.Tensor, s_tp1: torch.Tensor) -> torch.Tensor:
    """Gymnasium's reward: -1 on every step, also the one into the goal. Returns (...)."""
    return torch.full(s_tp1.shape[:-1], -1.0, dtype=s_tp1.dtype, device=s_tp1.device)


def reset_states(n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` start states of MountainCar-v0: position uniform(-0.6, -0.4), velocity 0. (n, 2)."""
    u = torch.rand((n,), generator=generator, dtype=torch.float64)
    position = RESET_LOW + (RESET_HIGH - RESET_LOW) * u  # numpy's uniform: low + (high - low) u
    return torch.stack((position, torch.zeros_like(position)), dim=-1)


# -- compiled twins (numba): one state as 2 floats, the next state returned as a tuple -----------
@njit(cache=True, nogil=True, fastmath=False)
def step_nb(position, velocity, a):
    """:func:`step` for one state: ``(position, velocity)`` of the next."""
    velocity += (a - 1) * FORCE + math.cos(3 * position) * (-GRAVITY)
    velocity = min(max(velocity, -MAX_SPEED), MAX_SPEED)  # np.clip
    position += velocity
    position = min(max(position, MIN_POSITION), MAX_POSITION)
    if position == MIN_POSITION and velocity < 0:
        velocity = 0.0
    return position, velocity


@njit(cache=True, nogil=True, fastmath=False)
def terminal_nb(position, velocity):
    """:func:`terminal` of one state."""
    return position >= GOAL_POSITION and velocity >= GOAL_VELOCITY


@njit(cache=True, nogil=True, fastmath=False)
def reward_nb(position, velocity, a, position_next, velocity_next):
    """:func:`reward` of one transition: -1."""
    return -1.0


ENV = Env(
    name="mountaincar",
    gym_id="MountainCar-v0",
    state_names=("position", "velocity"),
    action_names=("push left", "no push", "push right"),
    success="goal",
    reward_definition=REWARD_DEFINITION,
    step=step,
    reward=reward,
    terminal=terminal,
    reset_states=reset_states,
    probe=Probe(
        variable=0, low=MIN_POSITION, high=MAX_POSITION, fixed=(0.0, 0.0), label="position (m)"
    ),
    get_state=state_of,
    set_state=set_state_of,
    jit_step=step_nb,
    jit_reward=reward_nb,
    jit_terminal=terminal_nb,
    reward_max=-1.0,  # -1 on every step
)
